import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._checks import as_float, check_finite, check_times
from .base import AbstractExcitation


class Sampled(AbstractExcitation):
    """A force given as samples, interpolated between them.

    **Arguments:**

    - `ts`: (m,) increasing sample times (s).
    - `values`: (m, r) force samples (N); 1-D means one channel.
    - `interpolation`: `"linear"` (default) or `"zoh"` (zero-order hold: the value at
      t_j holds on [t_j, t_{j+1}), as a DAC outputs it). Outside [t_0, t_m-1] the end
      values hold.
    """

    ts: Float[Array, " m"]
    values: Float[Array, "m r"]
    interpolation: str = eqx.field(static=True)

    def __init__(self, ts, values, interpolation: str = "linear"):
        ts = as_float(ts, "ts", ndim=1)
        check_times(ts, "ts")
        v = as_float(values, "values")
        if v.ndim == 1:
            v = v[:, None]
        if v.ndim != 2 or v.shape[0] != ts.shape[0]:
            raise ValueError(
                f"`values` must be (m, r) with m = len(ts) = {ts.shape[0]}, got shape {v.shape}."
            )
        check_finite(v, "values")
        if interpolation not in ("linear", "zoh"):
            raise ValueError(f"`interpolation` must be 'linear' or 'zoh', got {interpolation!r}.")
        self.ts, self.values, self.interpolation = ts, v, interpolation

    @property
    def r(self) -> int:
        return self.values.shape[1]

    def __call__(self, t):
        if self.interpolation == "zoh":
            j = jnp.clip(jnp.searchsorted(self.ts, t, side="right") - 1, 0, self.ts.shape[0] - 1)
            return self.values[j]
        return jnp.stack(
            [jnp.interp(t, self.ts, self.values[:, i]) for i in range(self.values.shape[1])]
        )

    def jump_times(self, t0, t1):
        # Kinks (linear) or jumps (zoh) at every knot.
        return self.ts
