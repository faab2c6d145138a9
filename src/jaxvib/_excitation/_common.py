import jax.numpy as jnp
import numpy as np

from .._checks import as_float, concrete


def channel_array(value, name: str, r: int | None = None):
    """A 1-D float64 array of per-channel values (a scalar becomes one channel)."""
    a = as_float(value, name)
    if a.ndim == 0:
        a = a[None]
    if a.ndim != 1:
        raise ValueError(
            f"`{name}` must be a scalar or a 1-D array (one per channel), got shape {a.shape}."
        )
    if r is not None:
        if a.shape[0] == 1 and r > 1:
            a = jnp.broadcast_to(a, (r,))
        elif a.shape[0] != r:
            raise ValueError(
                f"`{name}` must have one value per force channel ({r}), got {a.shape[0]}."
            )
    return a


def concrete_or_none(x):
    if not concrete(x):
        return None
    return np.asarray(x)
