import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._common import channel_array, concrete_or_none
from .base import AbstractExcitation


class BangBang(AbstractExcitation):
    r"""Bang-bang (rectangular wave) forcing: $f_i(t) = a_i\,\mathrm{sign}(\sin(\omega_i t + \phi_i))$.

    Discontinuous: `jump_times` lists the switching instants so that `simulate` steps onto
    them. Under `jax.vmap`/`jit` over `omega` or `phases` the number of switches is not
    known at trace time: pass `max_switches` (per channel, over the simulated span).

    **Arguments:** `amplitudes` (N, per channel), `omega` (rad/s, scalar or per channel),
    `phases` (rad, default zeros), `max_switches` (optional static bound).
    """

    amplitudes: Float[Array, " r"]
    omega: Float[Array, " r"]
    phases: Float[Array, " r"]
    max_switches: int | None = eqx.field(static=True)

    def __init__(self, amplitudes, omega, phases=None, *, max_switches: int | None = None):
        self.amplitudes = channel_array(amplitudes, "amplitudes")
        r = self.amplitudes.shape[0]
        self.omega = channel_array(omega, "omega", r)
        self.phases = jnp.zeros(r) if phases is None else channel_array(phases, "phases", r)
        if max_switches is not None and (not isinstance(max_switches, int) or max_switches < 0):
            raise ValueError(f"`max_switches` must be a non-negative int, got {max_switches!r}.")
        self.max_switches = max_switches

    @property
    def r(self) -> int:
        return self.amplitudes.shape[0]

    def __call__(self, t):
        return self.amplitudes * jnp.sign(jnp.sin(self.omega * t + self.phases))

    def jump_times(self, t0, t1):
        # Switches where omega t + phi = k pi, i.e. t = (k pi - phi) / omega.
        w = concrete_or_none(self.omega)
        count = self.max_switches
        if count is None:
            if w is None or concrete_or_none(t0) is None or concrete_or_none(t1) is None:
                raise ValueError(
                    "BangBang under jit/vmap needs `max_switches=` (an upper bound on the "
                    "switches per channel over the simulated span), since omega is traced."
                )
            count = int(math.ceil(float(np.max(np.abs(w))) * (float(t1) - float(t0)) / math.pi)) + 2
        k0 = jnp.floor((self.omega * t0 + self.phases) / jnp.pi)
        k = k0[:, None] + jnp.arange(count)[None, :]
        ts = (k * jnp.pi - self.phases[:, None]) / self.omega[:, None]
        # Times outside [t0, t1] are harmless to the step-size controller; keep shape static.
        return jnp.sort(ts.reshape(-1))
