import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._common import channel_array, concrete_or_none
from .base import AbstractExcitation


class BangBang(AbstractExcitation):
    r"""Bang-bang (rectangular wave) forcing: $f_i(t) = a_i\,\mathrm{sign}(\sin(\omega_i t + \phi_i))$.

    Discontinuous: the switching instants $t_k = (k\pi - \phi_i)/\omega_i$ are listed by
    `jump_times`, and `simulate` steps onto them (diffrax `jump_ts`). The value comes from
    the half-period index k of t (+a_i for even k, -a_i for odd k, corrected against the
    computed $t_k$), so it is always $\pm a_i$, never the 0 that the sign of a rounded sine
    gives at a switch; at a switching instant it is the value after the switch, up to
    round-off in $t_k$.

    Under `jax.vmap`/`jit` over `omega` or `phases` the number of switches is not known at
    trace time: pass `max_switches`, an upper bound on the switches of any channel over the
    simulated span (too small a bound is a runtime error, not a silent loss of accuracy).

    **Arguments:** `amplitudes` (N, per channel), `omega` (rad/s, positive, scalar or per
    channel), `phases` (rad, default zeros), `max_switches` (optional static bound).

    **Example:** the forcing of Example 2, `BangBang([0.1, 0.0], 0.2)`.
    """

    amplitudes: Float[Array, " r"]
    omega: Float[Array, " r"]
    phases: Float[Array, " r"]
    max_switches: int | None = eqx.field(static=True)

    def __init__(self, amplitudes, omega, phases=None, *, max_switches: int | None = None):
        self.amplitudes = channel_array(amplitudes, "amplitudes")
        r = self.amplitudes.shape[0]
        self.omega = channel_array(omega, "omega", r)
        w = concrete_or_none(self.omega)
        if w is not None and not np.all(np.isfinite(w) & (w > 0)):
            raise ValueError(
                f"`omega` must be positive and finite (rad/s), got {w.tolist()}; flip the sign "
                "of the phase or amplitude instead of the frequency."
            )
        self.phases = jnp.zeros(r) if phases is None else channel_array(phases, "phases", r)
        if max_switches is not None and (
            isinstance(max_switches, bool)
            or not isinstance(max_switches, int | np.integer)
            or max_switches < 1
        ):
            raise ValueError(f"`max_switches` must be a positive int, got {max_switches!r}.")
        self.max_switches = None if max_switches is None else int(max_switches)

    @property
    def r(self) -> int:
        return self.amplitudes.shape[0]

    def _switch(self, k):
        # The one formula for switching instants, shared by __call__ and jump_times (k has
        # the channels on its last axis). Compiled in different programs the results may
        # still differ by an ulp or so (FMA contraction): simulate allows for that.
        return (k * jnp.pi - self.phases) / self.omega

    def __call__(self, t):
        k = jnp.floor((self.omega * t + self.phases) / jnp.pi)
        # Round-off in the phase may put t on the wrong side of its switch: correct k so
        # that t_k <= t < t_{k+1} holds for the computed switching instants.
        k = k - jnp.where(t < self._switch(k), 1.0, 0.0)
        k = k + jnp.where(t >= self._switch(k + 1), 1.0, 0.0)
        sign = 1.0 - 2.0 * jnp.mod(k, 2.0)
        return self.amplitudes * sign

    def jump_times(self, t0, t1):
        """The switching instants of every channel after t0, covering [t0, t1]; some lie
        beyond t1 (harmless to the step-size controller, and the shape stays static)."""
        count = self.max_switches
        if count is None:
            w = concrete_or_none(self.omega)
            if w is None or concrete_or_none(t0) is None or concrete_or_none(t1) is None:
                raise ValueError(
                    "BangBang under jit/vmap needs `max_switches=` (an upper bound on the "
                    "switches per channel over the simulated span), since omega is traced."
                )
            # At most floor(omega T / pi) + 1 switches of a channel fall in (t0, t1].
            count = int(math.ceil(float(np.max(w)) * (float(t1) - float(t0)) / math.pi)) + 1
        t0, t1 = (jnp.asarray(t, dtype=jnp.float64) for t in (t0, t1))
        return _jump_times(self, t0, t1, count)


@eqx.filter_jit
def _jump_times(excitation: BangBang, t0, t1, count: int):
    k0 = jnp.floor((excitation.omega * t0 + excitation.phases) / jnp.pi)
    k = k0[None, :] + 1.0 + jnp.arange(count, dtype=k0.dtype)[:, None]
    ts = jax.vmap(excitation._switch)(k).T
    ts = eqx.error_if(
        ts,
        jnp.any(ts[:, -1] < t1),
        "BangBang(max_switches=...) is too small: some channel switches more often over "
        "the simulated span; raise max_switches (omega * duration / pi + 1 suffices).",
    )
    return jnp.sort(ts.reshape(-1))
