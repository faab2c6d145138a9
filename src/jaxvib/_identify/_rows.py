"""Data of any record type as rows of Eq. (2): (x, v, a, f) per row, plus row weights."""

from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._checks import concrete
from .._record import SteadyStateRecord, TimeRecord


class Rows(eqx.Module):
    """Rows of the regression: each row j is one instant (or one sine/cosine component of a
    steady-state test) where x, v, a, f are known. Missing quantities are None."""

    x: Float[Array, "m n"] | None
    v: Float[Array, "m n"] | None
    a: Float[Array, "m n"] | None
    f: Float[Array, "m r"] | None
    B: Float[Array, "n r"] | None
    w: Float[Array, " m"]
    # True when every row is a sine or cosine component of a harmonic steady-state test
    # (Eqs. 25-28, 30-32): the diagnosis then speaks of frequencies and amplitude vectors.
    steady: bool = eqx.field(static=True, default=False)

    @property
    def n(self) -> int:
        for q in (self.x, self.v, self.a):
            if q is not None:
                return q.shape[1]
        raise AssertionError

    @property
    def m(self) -> int:
        return self.w.shape[0]

    def forces(self):
        return None if self.f is None else self.f @ self.B.T


def _steady_rows(rec: SteadyStateRecord) -> Rows:
    # Eqs. (25)-(28) (displacement) and (30)-(31) (acceleration): the sine rows, then the
    # cosine rows, of the harmonic components of x, v, a and f.
    w = rec.omega[:, None]
    A, Bc = rec.response_sin, rec.response_cos
    if rec.quantity == "x":
        x = jnp.concatenate([A, Bc])
        v = jnp.concatenate([-w * Bc, w * A])
        a = jnp.concatenate([-(w**2) * A, -(w**2) * Bc])
    else:
        a = jnp.concatenate([A, Bc])
        v = jnp.concatenate([Bc / w, -A / w])
        x = jnp.concatenate([-A / w**2, -Bc / w**2])
    f = jnp.concatenate([rec.force_sin, rec.force_cos])
    return Rows(x=x, v=v, a=a, f=f, B=rec.B, w=jnp.ones(f.shape[0]), steady=True)


def _time_rows(rec: TimeRecord) -> Rows:
    w = jnp.ones(rec.m) if rec.weights is None else rec.weights
    return Rows(x=rec.x, v=rec.v, a=rec.a, f=rec.f, B=rec.B, w=w)


def _records(data) -> list:
    if isinstance(data, TimeRecord | SteadyStateRecord):
        return [data]
    if isinstance(data, Sequence) and not isinstance(data, str):
        return [r for d in data for r in _records(d)]
    return []


_B_DIFFERS = (
    "Records stacked in one regression must share B; use one B that covers every force "
    "location (zero forces where a test does not drive)."
)


def check_values(data, stacked: bool = True) -> None:
    """The value checks of the data, on concrete arrays, with messages naming the record and
    the field. [`jaxvib.identify`][] runs these before its jitted fit (inside which the
    values are not known); `values_ok` is the traced counterpart."""
    recs = _records(data)
    if len(recs) == 1 and isinstance(recs[0], TimeRecord):
        # One time record (the common call): only its times and weights to check.
        rec = recs[0]
        t = np.asarray(rec.t)
        weights = rec.weights
        if not bool(np.all(t[1:] > t[:-1])) or (
            weights is not None and not bool(np.all(np.asarray(weights) >= 0))
        ):
            recs = [rec]  # the messages below
        else:
            return
    for i, rec in enumerate(recs):
        where = f"record {i}: " if len(recs) > 1 else ""
        if isinstance(rec, TimeRecord):
            t = np.asarray(rec.t)
            d = np.diff(t)
            if np.any(~(d > 0)):
                j = int(np.flatnonzero(~(d > 0))[0])
                raise ValueError(
                    f"{where}`t` must be strictly increasing; t[{j + 1}] = {t[j + 1]!r} follows "
                    f"t[{j}] = {t[j]!r}. Sort the record or drop duplicates."
                )
            if rec.weights is not None and np.any(~(np.asarray(rec.weights) >= 0)):
                raise ValueError(f"{where}`weights` must be non-negative and finite.")
        else:
            om = np.asarray(rec.omega)
            if np.any(~(om > 0)):
                k = int(np.flatnonzero(~(om > 0))[0])
                raise ValueError(
                    f"{where}`omega[{k}]` = {om[k]!r}: excitation frequencies must be positive "
                    "(rad/s)."
                )
    if stacked:
        Bs = [r.B for r in recs if r.B is not None]
        if len({np.shape(b) for b in Bs}) == 1 and not all(
            np.array_equal(np.asarray(b), np.asarray(Bs[0])) for b in Bs
        ):
            i = next(i for i, b in enumerate(Bs) if not np.array_equal(b, Bs[0]))
            raise ValueError(f"record {i} has a different B from record 0. " + _B_DIFFERS)


def values_ok(data, stacked: bool = True):
    """Scalar bool (traceable): the conditions of `check_values` hold."""
    ok = jnp.array(True)
    recs = _records(data)
    for rec in recs:
        if isinstance(rec, TimeRecord):
            ok = ok & jnp.all(jnp.diff(rec.t) > 0)
            if rec.weights is not None:
                ok = ok & jnp.all(rec.weights >= 0)
        else:
            ok = ok & jnp.all(rec.omega > 0)
    if stacked:
        Bs = [r.B for r in recs if r.B is not None]
        if len({b.shape for b in Bs}) == 1:
            for b in Bs[1:]:
                ok = ok & jnp.all(b == Bs[0])
    return ok


def as_rows(data) -> Rows:
    """Stack one record, or a sequence of records (several tests in one regression)."""
    if isinstance(data, TimeRecord):
        return _time_rows(data)
    if isinstance(data, SteadyStateRecord):
        return _steady_rows(data)
    if isinstance(data, Sequence) and not isinstance(data, str) and len(data) > 0:
        parts = [as_rows(d) for d in data]
        n = {p.n for p in parts}
        if len(n) != 1:
            raise ValueError(f"All records must have the same number of DOFs, got {sorted(n)}.")

        def cat(name):
            vals = [getattr(p, name) for p in parts]
            if any(v is None for v in vals):
                return None
            return jnp.concatenate(vals)

        Bs = [p.B for p in parts]
        if any(b is None for b in Bs):
            B = None
        else:
            shapes = {b.shape for b in Bs}
            if len(shapes) != 1:
                raise ValueError(
                    "Records stacked in one regression must have the same force channels "
                    f"(B shapes {sorted(shapes)}); pad B with zero columns to a common set."
                )
            B = Bs[0]
            if concrete(*Bs) and not all(np.array_equal(b, B) for b in Bs):
                raise ValueError(_B_DIFFERS)
        return Rows(
            x=cat("x"),
            v=cat("v"),
            a=cat("a"),
            f=cat("f"),
            B=B,
            w=cat("w"),
            steady=all(p.steady for p in parts),
        )
    raise TypeError(
        "`data` must be a TimeRecord, a SteadyStateRecord, or a non-empty sequence of them; "
        f"got {type(data).__name__}."
    )
