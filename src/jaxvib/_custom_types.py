"""Shared jaxtyping aliases.

Dimension names used throughout jaxvib:

- `n`: degrees of freedom (DOF) of the structural model;
- `r`: force (input) channels;
- `p`: sensed channels;
- `m`: time samples;
- `k`: excitation frequencies of a steady-state test.
"""

from typing import TypeAlias

from jaxtyping import Array, ArrayLike, Complex, Float, Int

Scalar: TypeAlias = Float[Array, ""]
ScalarLike: TypeAlias = Float[ArrayLike, ""] | float
Matrix: TypeAlias = Float[Array, "n n"]
Times: TypeAlias = Float[Array, " m"]

__all__ = [
    "Array",
    "ArrayLike",
    "Complex",
    "Float",
    "Int",
    "Matrix",
    "Scalar",
    "ScalarLike",
    "Times",
]
