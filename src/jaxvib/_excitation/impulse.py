import jax.numpy as jnp
from jaxtyping import Array, Float

from ._common import channel_array
from .base import AbstractExcitation


class Impulse(AbstractExcitation):
    r"""An impulse J (N s) per channel at the start of the record, applied as an initial
    velocity $\dot x(t_0) = M^{-1} B J$; the force is zero afterwards (free response).

    The paper scales the free response of Example 2 by "an impulsive force on the second
    mass": `Impulse([0.0, 1.0])` with B = I.
    """

    impulse: Float[Array, " r"]

    def __init__(self, impulse):
        self.impulse = channel_array(impulse, "impulse")

    @property
    def r(self) -> int:
        return self.impulse.shape[0]

    def __call__(self, t):
        return jnp.zeros_like(self.impulse) * t

    def initial_velocity_impulse(self):
        return self.impulse
