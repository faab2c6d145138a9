import jax.numpy as jnp
from jaxtyping import Array, Float

from .._checks import concrete
from ._common import channel_array
from .base import AbstractExcitation


class SweptSine(AbstractExcitation):
    r"""Frequency-swept harmonic (linear chirp):
    $f_i(t) = a_i \sin(\omega_0 t + \tfrac{1}{2}\,\dot\omega\, t^2 + \phi_i)$ with
    $\dot\omega = (\omega_1 - \omega_0)/T$; the instantaneous frequency sweeps from
    `omega0` at t = 0 to `omega1` at t = `duration`.

    **Arguments:** `amplitudes` (N, per channel), `omega0`, `omega1` (rad/s, scalar or per
    channel), `duration` (s), `phases` (rad, default zeros).
    """

    amplitudes: Float[Array, " r"]
    omega0: Float[Array, " r"]
    omega1: Float[Array, " r"]
    duration: Float[Array, ""]
    phases: Float[Array, " r"]

    def __init__(self, amplitudes, omega0, omega1, duration, phases=None):
        self.amplitudes = channel_array(amplitudes, "amplitudes")
        r = self.amplitudes.shape[0]
        self.omega0 = channel_array(omega0, "omega0", r)
        self.omega1 = channel_array(omega1, "omega1", r)
        self.duration = jnp.asarray(duration, dtype=jnp.float64)
        if self.duration.ndim != 0:
            raise ValueError("`duration` must be a scalar number of seconds.")
        if concrete(self.duration) and not float(self.duration) > 0:
            raise ValueError(f"`duration` must be positive, got {duration!r}.")
        self.phases = jnp.zeros(r) if phases is None else channel_array(phases, "phases", r)

    @property
    def r(self) -> int:
        return self.amplitudes.shape[0]

    def __call__(self, t):
        rate = (self.omega1 - self.omega0) / self.duration
        return self.amplitudes * jnp.sin(self.omega0 * t + 0.5 * rate * t**2 + self.phases)
