"""`ParametrisedModel`: matrices linear in theta, assembled from sparse element entries."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .base import AbstractParametrisedModel

_KINDS = ("M", "C", "K")


class ParametrisedModel(AbstractParametrisedModel):
    r"""A structure whose M, C, K are linear in the element parameters:
    $M(\theta) = \sum_i \theta_i M_i$, and likewise C and K, with each $M_i$ the (sparse)
    assembled element matrix of parameter i per unit value.

    Linearity is what makes Eq. (2) linear in theta (see
    [`jaxvib.ParametrisedLeastSquares`][]). The element matrices are stored as coordinate
    lists (parameter, row, column, value) for each of M, C, K, so assembly costs
    O(entries) and a 1000-DOF beam needs no (q, n, n) tensor.

    Usually built by [`jaxvib.parametrised_chain`][], [`jaxvib.parametrised_truss`][],
    [`jaxvib.shear_building`][] or [`jaxvib.fe_beam`][].

    **Arguments:**

    - `names`: parameter names (unique).
    - `theta`: nominal values, one per name.
    - `entries`: dict with keys "M", "C", "K", each a tuple `(param, row, col, value)` of
      equal-length 1-D arrays: entry `value` at (row, col) per unit of parameter `param`.
    - `n`: number of DOFs.
    - `B`: n x r force distribution (default identity).
    - `free`: which parameters are free (default all).
    - `positive`: which parameters the log transform keeps positive (default: those with a
      positive nominal value).
    """

    names: tuple[str, ...] = eqx.field(static=True)
    theta: Float[Array, " q"]
    free: tuple[bool, ...] = eqx.field(static=True)
    positive: tuple[bool, ...] = eqx.field(static=True)
    B: Float[Array, "n r"]
    param: dict[str, Int[Array, " e"]]
    row: dict[str, Int[Array, " e"]]
    col: dict[str, Int[Array, " e"]]
    value: dict[str, Float[Array, " e"]]

    def __init__(self, names, theta, entries, n: int, *, B=None, free=None, positive=None):
        names = tuple(str(s) for s in names)
        if len(set(names)) != len(names):
            raise ValueError(f"`names` must be unique, got {names}.")
        q = len(names)
        theta = np.asarray(theta, dtype=float)
        if theta.shape != (q,):
            raise ValueError(f"`theta` must hold {q} values (one per name), got {theta.shape}.")
        if not np.all(np.isfinite(theta)):
            raise ValueError(f"`theta` must be finite, got {theta.tolist()}.")
        self.names = names
        self.theta = jnp.asarray(theta)
        self.free = (True,) * q if free is None else tuple(bool(b) for b in free)
        self.positive = (
            tuple(bool(t > 0) for t in theta) if positive is None else tuple(map(bool, positive))
        )
        for nm, mask in (("free", self.free), ("positive", self.positive)):
            if len(mask) != q:
                raise ValueError(f"`{nm}` must hold {q} booleans, got {len(mask)}.")
        bad = [names[i] for i in range(q) if self.positive[i] and theta[i] <= 0]
        if bad:
            raise ValueError(
                f"Parameters {bad} are marked positive but their nominal value is <= 0."
            )
        self.B = jnp.eye(n) if B is None else jnp.asarray(B, dtype=jnp.float64)
        if self.B.ndim != 2 or self.B.shape[0] != n:
            raise ValueError(f"`B` must be n x r = {n} x r, got shape {self.B.shape}.")
        self.param, self.row, self.col, self.value = {}, {}, {}, {}
        for kind in _KINDS:
            p, r, c, v = (np.asarray(a) for a in entries.get(kind, ([], [], [], [])))
            if not (p.shape == r.shape == c.shape == v.shape) or p.ndim != 1:
                raise ValueError(f"`entries[{kind!r}]` must be four 1-D arrays of equal length.")
            if p.size and (p.min() < 0 or p.max() >= q or r.max() >= n or c.max() >= n):
                raise ValueError(f"`entries[{kind!r}]` indexes outside {q} parameters / {n} DOFs.")
            self.param[kind] = jnp.asarray(p, dtype=jnp.int32)
            self.row[kind] = jnp.asarray(r, dtype=jnp.int32)
            self.col[kind] = jnp.asarray(c, dtype=jnp.int32)
            self.value[kind] = jnp.asarray(v, dtype=jnp.float64)

    def matrices(self, theta):
        n = self.B.shape[0]
        out = []
        for kind in _KINDS:
            vals = theta[self.param[kind]] * self.value[kind]
            out.append(jnp.zeros((n, n)).at[self.row[kind], self.col[kind]].add(vals))
        return tuple(out)

    def acts_on(self, kind: str) -> np.ndarray:
        """Boolean mask of the parameters that enter matrix `kind` ("M", "C" or "K")."""
        mask = np.zeros(len(self.names), dtype=bool)
        mask[np.asarray(self.param[kind])] = True
        return mask

    def design(self, a, v, x):
        r"""The columns of Eq. (2) in theta: for samples a, v, x of shape (m, n),
        `Z[s, :, i]` $= M_i a_s + C_i v_s + K_i x_s$, so $\sum_i Z[s,:,i]\theta_i$ is the
        force $B f_s$. Shape (m, n, q)."""
        m, n = x.shape
        Z = jnp.zeros((m, n, len(self.names)))
        for kind, data in (("M", a), ("C", v), ("K", x)):
            Z = Z.at[:, self.row[kind], self.param[kind]].add(
                self.value[kind][None, :] * data[:, self.col[kind]]
            )
        return Z
