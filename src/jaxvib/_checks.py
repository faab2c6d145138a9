"""Structural (trace-time) checks with error messages that name the argument and the fix."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np


class _Unset:
    def __repr__(self):
        return "<unset>"


# Default of a deprecated keyword: tells "not given" from any value, None included.
UNSET = _Unset()


def renamed(new_value, old_value, *, new: str, old: str, where: str, default=None):
    """The value of a keyword argument renamed from `old` to `new` (the old spelling keeps
    working for one release, with a DeprecationWarning)."""
    if old_value is UNSET:
        return default if new_value is UNSET else new_value
    warnings.warn(
        f"{where}: `{old}=` is deprecated and will be removed; use `{new}=`.",
        DeprecationWarning,
        stacklevel=3,
    )
    if new_value is not UNSET:
        raise TypeError(f"{where}: give `{new}=` only (not also the deprecated `{old}=`).")
    return old_value


def as_float(x, name: str, *, ndim: int | None = None):
    """Convert `x` to a float64 (or complex128) JAX array, checking its rank."""
    if x is None:
        raise ValueError(f"`{name}` is required but was None.")
    if isinstance(x, jax.core.Tracer):  # an array already (a list of tracers is converted)
        arr = x
    else:
        try:
            arr = jnp.asarray(x)
        except TypeError as e:
            what = type(x).__name__
            if hasattr(x, "dtype"):
                what += f" of dtype {x.dtype}"
            raise TypeError(f"`{name}` must be an array of real numbers, got {what}.") from e
    if not (
        jnp.issubdtype(arr.dtype, jnp.floating) or jnp.issubdtype(arr.dtype, jnp.complexfloating)
    ):
        if jnp.issubdtype(arr.dtype, jnp.integer) or arr.dtype == jnp.bool_:
            arr = arr.astype(jnp.float64)
        else:
            raise TypeError(f"`{name}` must hold real numbers, got dtype {arr.dtype}.")
    if jnp.issubdtype(arr.dtype, jnp.complexfloating):
        arr = arr.astype(jnp.complex128)
    else:
        arr = arr.astype(jnp.float64)
    if ndim is not None and arr.ndim != ndim:
        raise ValueError(f"`{name}` must be {ndim}-dimensional, got shape {arr.shape}.")
    return arr


_LONG_QUANTITY = {"displacement": "x", "velocity": "v", "acceleration": "a"}


def quantity_arg(quantity, kind=UNSET, *, where: str, allowed=("x", "a"), default="x") -> str:
    """The one-letter measured quantity ("x", "v", "a") of a `quantity=` argument. The long
    names ("displacement", ...) and the old `kind=` keyword keep working for one release,
    with a DeprecationWarning."""
    if kind is not UNSET:  # one warning for the old keyword (its values were long names)
        q = renamed(quantity, kind, new="quantity", old="kind", where=where)
        q = _LONG_QUANTITY.get(q, q)
    else:
        q = default if quantity is UNSET else quantity
    if q in _LONG_QUANTITY:
        warnings.warn(
            f"{where}: quantity {q!r} is deprecated; use {_LONG_QUANTITY[q]!r}.",
            DeprecationWarning,
            stacklevel=3,
        )
        q = _LONG_QUANTITY[q]
    if q not in allowed:
        raise ValueError(f"{where}: `quantity` must be one of {allowed}, got {q!r}.")
    return q


def concrete(*xs) -> bool:
    """True when no leaf of `xs` is a JAX tracer (we are not under a transform): the one
    test that decides whether value checks and explanations can run."""
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(xs))


def check_finite(x, name: str) -> None:
    if concrete(x) and not bool(np.all(np.isfinite(np.asarray(x)))):
        bad = np.argwhere(~np.isfinite(np.asarray(x)))
        raise ValueError(
            f"`{name}` contains NaN or inf (first at index {tuple(int(i) for i in bad[0])}); "
            "remove or repair those samples."
        )


def check_square(x, name: str, n: int | None = None) -> None:
    if x.ndim != 2 or x.shape[0] != x.shape[1]:
        raise ValueError(f"`{name}` must be a square matrix, got shape {x.shape}.")
    if n is not None and x.shape[0] != n:
        raise ValueError(f"`{name}` must be {n} x {n} to match M, got shape {x.shape}.")


def check_symmetric(x, name: str, rtol: float = 1e-10) -> None:
    if not concrete(x):
        return
    a = np.asarray(x)
    scale = max(float(np.max(np.abs(a))), np.finfo(float).tiny)
    asym = float(np.max(np.abs(a - a.T)))
    if asym > rtol * scale:
        i, j = np.unravel_index(np.argmax(np.abs(a - a.T)), a.shape)
        raise ValueError(
            f"`{name}` must be symmetric: {name}[{i},{j}] = {a[i, j]:.6g} but "
            f"{name}[{j},{i}] = {a[j, i]:.6g}. Symmetrise it, e.g. ({name} + {name}.T) / 2, "
            "or pass symmetric=False for gyroscopic or circulatory systems."
        )


def check_positive_definite(x, name: str) -> None:
    if not concrete(x):
        return
    a = np.asarray(x)
    w = np.linalg.eigvalsh((a + a.T) / 2)
    if w[0] <= 0:
        raise ValueError(
            f"`{name}` must be positive definite; its smallest eigenvalue is {w[0]:.6g}. "
            "Check the units and that every DOF carries mass."
        )


def check_times(t, name: str = "t") -> None:
    if t.ndim != 1:
        raise ValueError(f"`{name}` must be a 1-D array of sample times, got shape {t.shape}.")
    if t.shape[0] < 2:
        raise ValueError(f"`{name}` must hold at least 2 sample times, got {t.shape[0]}.")
    check_finite(t, name)
    if concrete(t):
        tn = np.asarray(t)
        d = np.diff(tn)
        if np.any(d <= 0):
            i = int(np.argmax(d <= 0))
            raise ValueError(
                f"`{name}` must be strictly increasing; {name}[{i + 1}] = {float(tn[i + 1])!r} "
                f"follows {name}[{i}] = {float(tn[i])!r}. Sort the record or drop duplicates."
            )
