import jax.numpy as jnp
from jaxtyping import Array, Float

from .._checks import as_float
from .base import AbstractExcitation


class Multisine(AbstractExcitation):
    r"""Sum of harmonics per channel: $f_i(t) = \sum_l a_{il}\sin(\omega_l t + \phi_{il})$.

    **Arguments:**

    - `amplitudes`: (r, L) amplitudes (N); a 1-D array means one channel.
    - `omegas`: (L,) frequencies in rad/s, shared by the channels.
    - `phases`: (r, L) phases (rad); default zeros. Schroeder or random phases keep the
      crest factor low and the channels independent.
    """

    amplitudes: Float[Array, "r L"]
    omegas: Float[Array, " L"]
    phases: Float[Array, "r L"]

    def __init__(self, amplitudes, omegas, phases=None):
        a = as_float(amplitudes, "amplitudes")
        if a.ndim == 1:
            a = a[None, :]
        if a.ndim != 2:
            raise ValueError(f"`amplitudes` must be (r, L), got shape {a.shape}.")
        w = as_float(omegas, "omegas", ndim=1)
        if w.shape[0] != a.shape[1]:
            raise ValueError(
                f"`omegas` must have one frequency per harmonic ({a.shape[1]}), got {w.shape[0]}."
            )
        p = jnp.zeros_like(a) if phases is None else as_float(phases, "phases")
        if p.ndim == 1:
            p = p[None, :]
        if p.shape != a.shape:
            raise ValueError(
                f"`phases` must have shape {a.shape} like `amplitudes`, got {p.shape}."
            )
        self.amplitudes, self.omegas, self.phases = a, w, p

    @property
    def r(self) -> int:
        return self.amplitudes.shape[0]

    def __call__(self, t):
        return jnp.sum(self.amplitudes * jnp.sin(self.omegas[None, :] * t + self.phases), axis=1)
