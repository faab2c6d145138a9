"""Builders for the paper's example structures (Figs. 1-4, Examples 1-2).

Each returns a [`jaxvib.StructuralModel`][]; the defaults are the paper's parameters (see
`RECONSTRUCTION.md` in the paper folder for what the OCR lost).
"""

from ._beam import (
    cantilever_beam as cantilever_beam,
    cantilever_eigenvalues as cantilever_eigenvalues,
)
from ._chain import spring_mass_chain as spring_mass_chain
from ._examples import example1 as example1, example1_prior as example1_prior, example2 as example2
from ._membrane import membrane as membrane, membrane_frequencies as membrane_frequencies
from ._truss import plane_truss as plane_truss

__all__ = [
    "cantilever_beam",
    "cantilever_eigenvalues",
    "example1",
    "example1_prior",
    "example2",
    "membrane",
    "membrane_frequencies",
    "plane_truss",
    "spring_mass_chain",
]
