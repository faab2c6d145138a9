import jax.numpy as jnp
from jaxtyping import Array, Float

from ._common import channel_array
from .base import AbstractExcitation


class Harmonic(AbstractExcitation):
    r"""Harmonic forcing of Eq. (22): $f_i(t) = a_i \sin(\omega_i t + \phi_i)$.

    **Arguments:**

    - `amplitudes`: a_i (N), one per force channel.
    - `omega`: frequency in rad/s, a scalar or one per channel.
    - `phases`: phi_i (rad), default zeros.
    """

    amplitudes: Float[Array, " r"]
    omega: Float[Array, " r"]
    phases: Float[Array, " r"]

    def __init__(self, amplitudes, omega, phases=None):
        self.amplitudes = channel_array(amplitudes, "amplitudes")
        r = self.amplitudes.shape[0]
        self.omega = channel_array(omega, "omega", r)
        self.phases = jnp.zeros(r) if phases is None else channel_array(phases, "phases", r)

    @property
    def r(self) -> int:
        return self.amplitudes.shape[0]

    def __call__(self, t):
        return self.amplitudes * jnp.sin(self.omega * t + self.phases)
