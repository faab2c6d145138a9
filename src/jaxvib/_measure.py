"""Measurement models: which quantities are sensed, and Gaussian noise with explicit keys."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._checks import concrete
from ._excitation import AbstractExcitation, Sampled
from ._record import TimeRecord

_CHANNELS = ("x", "v", "a", "f")


def _as_names(on) -> tuple[str, ...]:
    # `on="f"` means one quantity, not the characters of a string.
    return (on,) if isinstance(on, str) else tuple(on)


class GaussianNoise(eqx.Module):
    r"""Additive white Gaussian measurement noise.

    Each sensed channel j of each quantity in `on` gets noise of standard deviation
    `relative * RMS(channel j)` (per channel, over the record) or `absolute` (same units as
    the quantity). Exactly one of `relative`, `absolute` is given.

    **Arguments:**

    - `relative`: noise-to-signal RMS ratio, e.g. 0.01 for 1%.
    - `absolute`: standard deviation.
    - `on`: quantities to corrupt, any of `"x", "v", "a", "f"` (`"f"` is noise on the
      *measured* force).

    **Example:** `noisy = jaxvib.GaussianNoise(relative=0.01)(record, key=jax.random.key(0))`
    """

    relative: float | jax.Array | None = None
    absolute: float | jax.Array | None = None
    on: tuple[str, ...] = eqx.field(static=True, default=("x", "v", "a"), converter=_as_names)

    def __check_init__(self):
        if (self.relative is None) == (self.absolute is None):
            raise ValueError("GaussianNoise needs exactly one of `relative=` or `absolute=`.")
        bad = [q for q in self.on if q not in _CHANNELS]
        if bad or not self.on:
            raise ValueError(f"`on` must name some of {_CHANNELS}, got {self.on!r}.")
        for name in ("relative", "absolute"):
            level = getattr(self, name)
            if level is not None and concrete(level):
                lv = np.asarray(level)
                if not np.all(np.isfinite(lv)) or np.any(lv < 0):
                    raise ValueError(f"`{name}` must be non-negative and finite, got {level!r}.")

    def sigma(self, values: jax.Array) -> jax.Array:
        """Per-channel standard deviation for data `values` (m, channels)."""
        if self.relative is not None:
            return self.relative * jnp.sqrt(jnp.mean(values**2, axis=0))
        return jnp.broadcast_to(jnp.asarray(self.absolute, dtype=values.dtype), values.shape[1:])

    def __call__(self, record: TimeRecord, *, key: jax.Array) -> TimeRecord:
        """The record with noise added to the quantities in `on` (one key split per quantity)."""
        keys = jax.random.split(key, len(_CHANNELS))
        out = {}
        for q, k in zip(_CHANNELS, keys, strict=True):
            val = getattr(record, q)
            if q in self.on:
                if val is None:
                    raise ValueError(
                        f"GaussianNoise(on={self.on!r}) corrupts `{q}`, which the record lacks."
                    )
                val = val + self.sigma(val)[None, :] * jax.random.normal(k, val.shape, val.dtype)
            out[q] = val
        return TimeRecord(t=record.t, B=record.B, weights=record.weights, info=record.info, **out)


def measure(record: TimeRecord, *, quantities=("x", "v", "a", "f"), dofs=None) -> TimeRecord:
    """Keep only the sensed quantities and DOFs of a simulated record.

    **Arguments:** `quantities`: which of `"x", "v", "a", "f"` are measured; `dofs`: the
    sensed DOF indices (default all).
    """
    bad = [q for q in quantities if q not in _CHANNELS]
    if bad:
        raise ValueError(f"`quantities` must be some of {_CHANNELS}, got {quantities!r}.")
    rec = record if dofs is None else record.select(dofs)
    keep = {q: getattr(rec, q) if q in quantities else None for q in _CHANNELS}
    return TimeRecord(t=rec.t, B=rec.B, weights=rec.weights, info=rec.info, **keep)


def realised(
    excitation: AbstractExcitation, ts, noise: GaussianNoise, *, key: jax.Array
) -> Sampled:
    """The force the structure actually feels when the commanded `excitation` is realised
    with error: commanded samples at `ts` plus `noise`, linearly interpolated. Simulate with
    this and keep the commanded force in the record to study the paper's "discrepancies
    between commanded and realized excitations"."""
    f = excitation.sample(ts)
    return Sampled(ts, f + noise.sigma(f)[None, :] * jax.random.normal(key, f.shape, f.dtype))
