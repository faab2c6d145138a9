"""Measured data: transient time records and harmonic steady-state records."""

import dataclasses
import warnings

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._checks import UNSET, as_float, check_finite, check_times, concrete, quantity_arg


def _pairs(val) -> tuple:
    if isinstance(val, dict):
        return tuple((k, tuple(v) if isinstance(v, list) else v) for k, v in val.items())
    return tuple(val)


@dataclasses.dataclass(frozen=True)
class RecordInfo:
    r"""What a record file said about its data, beside the numbers (hashable, so that a
    [`jaxvib.TimeRecord`][] carrying it still works under `jax.jit`).

    **Fields** (dictionaries are stored as tuples of pairs; `dict(info.units)` reads them):

    - `units`: quantity -> the SI unit its values are in, e.g. `{"a": "m/s^2", "f": "N"}`.
    - `file_units`: quantity -> the unit the file gave, where it differs from SI or was
      missing (`"(none given; taken as SI)"`), e.g. `{"a": "g"}`.
    - `dofs`: one label per response DOF, in column order, e.g. `("3+X", "3+Y", "5+Z")`
      (UFF node and direction) or `("chan 7",)` (strong motion).
    - `forces`: one label per force channel (where it acts).
    - `unmapped`: sentences naming what the reader found but could not map to a DOF or a
      quantity (skipped datasets, channels of unknown type).
    - `source`: the file and its format.
    """

    units: tuple = ()
    file_units: tuple = ()
    dofs: tuple = ()
    forces: tuple = ()
    unmapped: tuple = ()
    source: str = ""

    def __post_init__(self):
        for name in ("units", "file_units", "dofs", "forces", "unmapped"):
            object.__setattr__(self, name, _pairs(getattr(self, name)))

    def describe(self) -> str:
        """A few lines for printing: units, DOF labels and what was not mapped."""
        lines = []
        if self.source:
            lines.append(f"source: {self.source}")
        if self.units:
            conv = dict(self.file_units)
            lines.append(
                "units: "
                + ", ".join(
                    f"{q} in {u}" + (f" (file: {conv[q]})" if q in conv else "")
                    for q, u in self.units
                )
            )
        if self.dofs:
            lines.append("DOFs: " + ", ".join(f"{i + 1}={d}" for i, d in enumerate(self.dofs)))
        if self.forces:
            lines.append(
                "forces: " + ", ".join(f"f{j + 1} at {d}" for j, d in enumerate(self.forces))
            )
        lines += [f"not mapped: {u}" for u in self.unmapped]
        return "\n".join(lines)


class TimeRecord(eqx.Module):
    r"""Sampled transient response of one test.

    **Fields:**

    - `t`: (m,) sample times (s), strictly increasing.
    - `x`, `v`, `a`: (m, n) displacement, velocity, acceleration at the DOFs; any may be
      None (not measured).
    - `f`: (m, r) applied force channels (N); None for a free response.
    - `B`: (n, r) force distribution (the DOFs the channels drive); default the identity
      when r = n.
    - `weights`: optional (m,) non-negative per-sample weights for the regression (0/1
      weights let records of different lengths share one shape, so sweeps can vmap).
    - `info`: optional [`jaxvib.RecordInfo`][] from a file reader (units, DOF labels, what
      could not be mapped); static metadata, ignored by the numerics.

    All arrays are converted to float64; shapes are checked when the record is built.
    """

    t: Float[Array, " m"]
    x: Float[Array, "m n"] | None
    v: Float[Array, "m n"] | None
    a: Float[Array, "m n"] | None
    f: Float[Array, "m r"] | None
    B: Float[Array, "n r"] | None
    weights: Float[Array, " m"] | None
    info: RecordInfo | None = eqx.field(static=True)

    def __init__(self, t, x=None, v=None, a=None, f=None, B=None, weights=None, info=None):
        t = as_float(t, "t", ndim=1)
        check_times(t)
        m = t.shape[0]
        fields = {}
        n = None
        for name, val in (("x", x), ("v", v), ("a", a), ("f", f)):
            if val is None:
                fields[name] = None
                continue
            arr = as_float(val, name)
            if arr.ndim == 1:
                arr = arr[:, None]
            if arr.ndim != 2 or arr.shape[0] != m:
                raise ValueError(
                    f"`{name}` must have shape (m, channels) with m = len(t) = {m}, got "
                    f"shape {arr.shape}."
                )
            check_finite(arr, name)
            if name != "f":
                if n is not None and arr.shape[1] != n:
                    raise ValueError(
                        f"`{name}` has {arr.shape[1]} channels but the other responses have "
                        f"{n}; x, v and a must be measured at the same DOFs."
                    )
                n = arr.shape[1]
            fields[name] = arr
        if all(fields[q] is None for q in ("x", "v", "a")):
            raise ValueError("A TimeRecord needs at least one of `x`, `v`, `a`.")
        Bv = None
        if B is not None:
            Bv = as_float(B, "B")
            if Bv.ndim == 1:
                Bv = Bv[:, None]
            if Bv.ndim != 2 or (n is not None and Bv.shape[0] != n):
                raise ValueError(
                    f"`B` must be (n, r) with n = {n} response channels, got shape {Bv.shape}."
                )
            if fields["f"] is not None and Bv.shape[1] != fields["f"].shape[1]:
                raise ValueError(
                    f"`B` has {Bv.shape[1]} columns but `f` has {fields['f'].shape[1]} force "
                    "channels; give one column of B per force channel."
                )
            check_finite(Bv, "B")
        elif fields["f"] is not None:
            r = fields["f"].shape[1]
            if n is not None and r != n:
                raise ValueError(
                    f"`f` has {r} channels but the response has {n} DOFs: give `B` (n x r), "
                    "the DOFs each force channel drives."
                )
            Bv = jnp.eye(r)
        if weights is not None:
            weights = as_float(weights, "weights", ndim=1)
            if weights.shape[0] != m:
                raise ValueError(
                    f"`weights` must have one value per sample ({m}), got {weights.shape[0]}."
                )
            check_finite(weights, "weights")
            if concrete(weights) and np.any(np.asarray(weights) < 0):
                raise ValueError("`weights` must be non-negative.")
        if info is not None and not isinstance(info, RecordInfo):
            raise TypeError(
                f"`info` must be a jaxvib.RecordInfo or None, got {type(info).__name__}."
            )
        self.info = info
        self.weights = weights
        self.t = t
        self.x, self.v, self.a, self.f = fields["x"], fields["v"], fields["a"], fields["f"]
        self.B = Bv

    @property
    def n(self) -> int:
        """Number of response channels (DOFs)."""
        for q in (self.x, self.v, self.a):
            if q is not None:
                return q.shape[1]
        raise AssertionError

    @property
    def m(self) -> int:
        """Number of samples."""
        return self.t.shape[0]

    @property
    def forces(self) -> Float[Array, "m n"] | None:
        """DOF forces f B^T (m, n), the U matrix of Eq. (5)."""
        if self.f is None:
            return None
        return self.f @ self.B.T

    def require(self, *names: str, who: str) -> None:
        """Raise a clear error when a quantity `who` needs was not measured."""
        missing = [q for q in names if getattr(self, q) is None]
        if missing:
            raise ValueError(
                f"{who} needs {', '.join(names)} in the record; missing: {', '.join(missing)}."
            )

    def select(self, dofs) -> "TimeRecord":
        """The record seen at a subset of DOFs (and the force channels that drive them)."""
        idx = np.asarray(dofs, dtype=int)
        pick = lambda q: None if q is None else q[:, idx]
        return TimeRecord(
            t=self.t,
            x=pick(self.x),
            v=pick(self.v),
            a=pick(self.a),
            f=self.f,
            B=None if self.B is None else self.B[idx],
            weights=self.weights,
            info=None
            if self.info is None
            else dataclasses.replace(self.info, dofs=tuple(self.info.dofs[i] for i in idx))
            if len(self.info.dofs) == self.n
            else self.info,
        )


class SteadyStateRecord(eqx.Module):
    r"""Harmonic steady-state amplitudes of K tests (Eqs. 22-23).

    At excitation frequency $\omega_k$ the force is $f = S_k \sin\omega_k t + C_k\cos\omega_k t$
    and the steady response $x = A_k \sin\omega_k t + B_k \cos\omega_k t$.

    **Fields:**

    - `omega`: (K,) excitation frequencies (rad/s).
    - `force_sin`, `force_cos`: (K, r) force amplitudes S_k, C_k.
    - `response_sin`, `response_cos`: (K, n) response amplitudes A_k, B_k.
    - `quantity`: `"x"` (displacement) or `"a"` (acceleration): what the response
      amplitudes are. (`kind="displacement"`/`"acceleration"` is the deprecated spelling.)
    - `B`: (n, r) force distribution, default the identity.
    """

    omega: Float[Array, " K"]
    force_sin: Float[Array, "K r"]
    force_cos: Float[Array, "K r"]
    response_sin: Float[Array, "K n"]
    response_cos: Float[Array, "K n"]
    quantity: str = eqx.field(static=True)
    B: Float[Array, "n r"]

    def __init__(
        self,
        omega,
        force_sin,
        force_cos,
        response_sin,
        response_cos,
        quantity: str = UNSET,
        B=None,
        *,
        kind: str = UNSET,
    ):
        quantity = quantity_arg(quantity, kind, where="SteadyStateRecord")
        omega = as_float(omega, "omega", ndim=1)
        K = omega.shape[0]
        check_finite(omega, "omega")
        if concrete(omega) and np.any(np.asarray(omega) <= 0):
            raise ValueError("`omega` must hold positive excitation frequencies (rad/s).")
        arrs = {}
        for name, val in (
            ("force_sin", force_sin),
            ("force_cos", force_cos),
            ("response_sin", response_sin),
            ("response_cos", response_cos),
        ):
            a = as_float(val, name)
            if a.ndim == 1:
                a = a[:, None]
            if a.ndim != 2 or a.shape[0] != K:
                raise ValueError(
                    f"`{name}` must be (K, channels) with K = len(omega) = {K}, got {a.shape}."
                )
            check_finite(a, name)
            arrs[name] = a
        if arrs["force_sin"].shape != arrs["force_cos"].shape:
            raise ValueError("`force_sin` and `force_cos` must have the same shape (K, r).")
        if arrs["response_sin"].shape != arrs["response_cos"].shape:
            raise ValueError("`response_sin` and `response_cos` must have the same shape (K, n).")
        n, r = arrs["response_sin"].shape[1], arrs["force_sin"].shape[1]
        if B is None:
            if r != n:
                raise ValueError(f"`B` (n x r = {n} x {r}) is required when r != n.")
            B = jnp.eye(n)
        B = as_float(B, "B", ndim=2)
        if B.shape != (n, r):
            raise ValueError(f"`B` must be (n, r) = ({n}, {r}), got {B.shape}.")
        self.omega = omega
        self.force_sin, self.force_cos = arrs["force_sin"], arrs["force_cos"]
        self.response_sin, self.response_cos = arrs["response_sin"], arrs["response_cos"]
        self.quantity = quantity
        self.B = B

    @property
    def kind(self) -> str:
        """Deprecated: `"displacement"` or `"acceleration"`; use `quantity` ("x" or "a")."""
        warnings.warn(
            "SteadyStateRecord.kind is deprecated; use .quantity ('x' or 'a').",
            DeprecationWarning,
            stacklevel=2,
        )
        return {"x": "displacement", "a": "acceleration"}[self.quantity]

    @property
    def n(self) -> int:
        return self.response_sin.shape[1]
