import numpy as np


def _bounded(value, name: str, shape, *, strict: bool) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if shape is not None:
        try:
            a = np.broadcast_to(a, shape).copy()
        except ValueError as e:
            raise ValueError(
                f"`{name}` must be a scalar or have shape {shape}, got shape {a.shape}."
            ) from e
    if not np.all(np.isfinite(a)):
        raise ValueError(f"`{name}` must be finite, got {value!r}.")
    if np.any(a <= 0) if strict else np.any(a < 0):
        word = "positive" if strict else "non-negative"
        raise ValueError(f"`{name}` must be {word}, got {value!r}.")
    return a


def positive(value, name: str, shape=None) -> np.ndarray:
    """A float array of strictly positive, finite values (broadcast to `shape`)."""
    return _bounded(value, name, shape, strict=True)


def nonnegative(value, name: str, shape=None) -> np.ndarray:
    """A float array of finite values >= 0 (broadcast to `shape`)."""
    return _bounded(value, name, shape, strict=False)


def positions(value, name: str, length: float, count: int | None = None) -> np.ndarray:
    a = np.atleast_1d(np.asarray(value, dtype=float))
    if a.ndim != 1:
        raise ValueError(f"`{name}` must be a 1-D list of positions, got shape {a.shape}.")
    if count is not None and a.shape[0] != count:
        raise ValueError(f"`{name}` must hold {count} positions, got {a.shape[0]}.")
    if not np.all(np.isfinite(a)) or np.any(a <= 0) or np.any(a > length):
        raise ValueError(f"`{name}` must lie in (0, {length}], got {a.tolist()}.")
    return a
