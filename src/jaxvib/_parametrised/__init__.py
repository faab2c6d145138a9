from .assembled import ParametrisedModel as ParametrisedModel
from .base import AbstractParametrisedModel as AbstractParametrisedModel
from .builders import (
    fe_beam as fe_beam,
    parametrised_chain as parametrised_chain,
    parametrised_truss as parametrised_truss,
    shear_building as shear_building,
)
