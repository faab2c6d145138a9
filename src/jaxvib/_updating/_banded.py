r"""The lowest modes of banded (K, M): shift-invert subspace iteration on block-tridiagonal
matrices, O(n b^2) per factorisation and O(n b) per solved column instead of O(n^3) and
O(n^2) dense.

A symmetric matrix of semi-bandwidth w (entries only where |i - j| <= w) is, in blocks of
b >= w consecutive DOFs, block tridiagonal: diagonal blocks D_i and sub-diagonal blocks
E_i = A[block i+1, block i]. Its Cholesky factor is block bidiagonal,
L_ii L_ii^T = D_i - F_{i-1} F_{i-1}^T with F_{i-1} = E_{i-1} L_{i-1,i-1}^{-T}, one
`lax.scan` over the n / b blocks; the diagonal factors are kept as explicit inverses, so
the triangular solves are small matrix products (they batch over right-hand sides, tangents
and vmapped models without a LAPACK call per column). The DOFs are padded to a multiple of
b with K = 1, M = 0 there (infinite eigenvalues: the shift-invert iteration never sees
them).
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero

from .. import _linalg
from ._eigen import _SQRT_EPS, _subspace_iterate, _subspace_tangents, subspace_sizes


def bandwidth(pm) -> int:
    """Semi-bandwidth max |row - col| of the M and K entries of a ParametrisedModel
    (concrete coordinate lists)."""
    w = 0
    for kind in ("M", "K"):
        r, c = np.asarray(pm.row[kind]), np.asarray(pm.col[kind])
        if r.size:
            w = max(w, int(np.max(np.abs(r - c))))
    return w


class BandedModes(eqx.Module):
    r"""The k lowest modes of a banded model (FE meshes numbered along their length), by
    the shift-invert subspace iteration of [`jaxvib.SubspaceModes`][] on block-tridiagonal
    matrices: the same iteration, Ritz step and exact derivatives (modal part plus the
    series on the complement), with every factorisation, solve and product with M in
    O(n b) per column rather than O(n^2) (b the block size, at least the bandwidth).

    [`jaxvib.update_model`][] uses it by default above 50 DOFs when the parametrised
    model's bandwidth is at most n / 8 (e.g. `fe_beam`: 3); it assembles the blocks
    straight from the element entries (no dense n x n matrix, no dense tangents).

    **Arguments:** `bandwidth` (semi-bandwidth w of K and M: entries only where
    |i - j| <= w), `block_size` (default max(w, 16)), and `guard`, `block`, `tol`,
    `max_iter`, `shift` as for [`jaxvib.SubspaceModes`][].

    Called with dense (K, M) it extracts the blocks (entries outside the band are
    ignored: give the true bandwidth).
    """

    bandwidth: int = eqx.field(static=True)
    block_size: int | None = eqx.field(static=True, default=None)
    guard: int | None = eqx.field(static=True, default=None)
    block: int | None = eqx.field(static=True, default=None)
    tol: float = eqx.field(static=True, default=1e-8)
    max_iter: int = eqx.field(static=True, default=500)
    shift: float | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        if not isinstance(self.bandwidth, int | np.integer) or self.bandwidth < 0:
            raise ValueError(f"`bandwidth` must be a non-negative integer, got {self.bandwidth!r}.")
        if self.block_size is not None and self.block_size < max(self.bandwidth, 1):
            raise ValueError(
                f"`block_size` must be at least the bandwidth {self.bandwidth}, got "
                f"{self.block_size}."
            )

    @property
    def b(self) -> int:
        return max(self.bandwidth, 16) if self.block_size is None else self.block_size

    def sizes(self, n: int, k: int) -> tuple[int, int]:
        return subspace_sizes(n, k, self.guard, self.block)

    def blocks(self, n: int):
        """Static block layout: (number of blocks, padded size)."""
        nb = -(-n // self.b)
        return nb, nb * self.b

    def from_dense(self, A):
        """Blocks (D, E) of a dense n x n matrix (zero-padded)."""
        n = A.shape[0]
        b = self.b
        nb, N = self.blocks(n)
        Ap = jnp.zeros((N, N), A.dtype).at[:n, :n].set(A)
        blk = Ap.reshape(nb, b, nb, b)
        i = jnp.arange(nb)
        D = blk[i, :, i, :]
        E = blk[i[1:], :, i[:-1], :]
        return D, E

    def from_entries(self, n: int, param, row, col, value, theta):
        """Blocks (D, E) of sum_e theta[param_e] value_e at (row_e, col_e) (an element
        assembly; entries above the diagonal blocks are the mirror of those below)."""
        b = self.b
        nb, _ = self.blocks(n)
        vals = theta[param] * value
        bi, bj = row // b, col // b
        ri, cj = row % b, col % b
        D = jnp.zeros((nb, b, b), vals.dtype)
        D = D.at[jnp.where(bi == bj, bi, nb), ri, cj].add(vals, mode="drop")
        E = jnp.zeros((max(nb - 1, 0), b, b), vals.dtype)
        E = E.at[jnp.where(bi == bj + 1, bj, nb), ri, cj].add(vals, mode="drop")
        return D, E

    def modes_of(self, pm, theta, k: int):
        """The k lowest modes of the parametrised model `pm` at `theta` (all q values),
        assembled in blocks from its element entries."""
        n = pm.n
        Kb = self.from_entries(n, pm.param["K"], pm.row["K"], pm.col["K"], pm.value["K"], theta)
        Mb = self.from_entries(n, pm.param["M"], pm.row["M"], pm.col["M"], pm.value["M"], theta)
        return _banded_modes(Kb, Mb, n, k, self)

    def __call__(self, K, M, k: int):
        return _banded_modes(self.from_dense(K), self.from_dense(M), K.shape[0], k, self)


# --- block-tridiagonal algebra (blocks: D (nb, b, b), E (nb - 1, b, b)) -----------------
def _matmul(A, X):
    """A X for block-tridiagonal symmetric A and X of shape (nb, b, c)."""
    D, E = A
    Y = jnp.einsum("iab,ibc->iac", D, X)
    if E.shape[0]:
        Y = Y.at[1:].add(jnp.einsum("iab,ibc->iac", E, X[:-1]))
        Y = Y.at[:-1].add(jnp.einsum("iba,ibc->iac", E, X[1:]))
    return Y


def _cholesky(D, E):
    """Block Cholesky A = L L^T: inverses of the diagonal factors (nb, b, b) and the
    sub-diagonal blocks F (nb - 1, b, b) of L."""
    b = D.shape[1]
    eye = jnp.eye(b, dtype=D.dtype)

    def factor(S):
        L = _linalg.cholesky((S + S.T) / 2)
        return _linalg.solve_lower(L, eye)

    Linv0 = factor(D[0])
    if not E.shape[0]:
        return Linv0[None], E

    def step(Linv_prev, de):
        Di, Ei = de
        F = Ei @ Linv_prev.T  # L[i, i-1] = E_{i-1} L_{i-1}^{-T}
        Linv = factor(Di - F @ F.T)
        return Linv, (Linv, F)

    _, (Linv, F) = jax.lax.scan(step, Linv0, (D[1:], E))
    return jnp.concatenate([Linv0[None], Linv]), F


def _solve(fac, Y):
    """(L L^T)^-1 Y for Y of shape (nb, b, c)."""
    Linv, F = fac
    z0 = Linv[0] @ Y[0]
    if not F.shape[0]:
        return (Linv[0].T @ z0)[None]

    def fwd(z_prev, lfy):
        Li, Fi, yi = lfy
        z = Li @ (yi - Fi @ z_prev)
        return z, z

    _, Z = jax.lax.scan(fwd, z0, (Linv[1:], F, Y[1:]))
    Z = jnp.concatenate([z0[None], Z])
    x_last = Linv[-1].T @ Z[-1]

    def bwd(x_next, lfz):
        Li, Fi, zi = lfz  # F_i = L[i+1, i]
        x = Li.T @ (zi - Fi.T @ x_next)
        return x, x

    _, X = jax.lax.scan(bwd, x_last, (Linv[:-1], F, Z[:-1]), reverse=True)
    return jnp.concatenate([X, x_last[None]])


def _banded_primal(Kb, Mb, n, k, opts):
    b = opts.b
    nb, N = opts.blocks(n)
    KD, KE = Kb
    MD, ME = Mb
    pad = jnp.arange(N) >= n
    padD = pad.reshape(nb, b)
    # Padding DOFs: K = 1 (decoupled, positive), M = 0: infinite eigenvalues.
    eye_pad = jnp.eye(b)[None] * padD[:, :, None]
    trK, trM = (
        jnp.sum(jnp.diagonal(KD, axis1=1, axis2=2)),
        jnp.sum(jnp.diagonal(MD, axis1=1, axis2=2)),
    )
    s = _SQRT_EPS * trK / trM if opts.shift is None else jnp.asarray(opts.shift, KD.dtype)
    fac = _cholesky(KD + s * MD + eye_pad, KE + s * ME)

    def mmul(X):
        c = X.shape[-1] if X.ndim > 1 else None
        Xb = X.reshape(nb, b, -1)
        Y = _matmul(Mb, Xb).reshape(N, -1)
        return Y if c is not None else Y[:, 0]

    def inv(Y):
        Yb = Y.reshape(nb, b, -1)
        X = _solve(fac, Yb).reshape(N, -1)
        return X if Y.ndim > 1 else X[:, 0]

    mu, X, it = _subspace_iterate(N, mmul, inv, k, opts)
    return mu - s, X, s, inv, mmul, it


@functools.partial(jax.custom_jvp, nondiff_argnums=(2, 3, 4))
def _banded_modes(Kb, Mb, n, k, opts):
    lam, Phi, _, _, _, _ = _banded_primal(Kb, Mb, n, k, opts)
    return lam[:k], Phi[:n, :k]


def _banded_modes_jvp(n, k, opts, primals, tangents):
    Kb, Mb = primals
    dKb, dMb = tangents
    lam, Phi, s, inv, mmul, _ = _banded_primal(Kb, Mb, n, k, opts)
    b = opts.b
    nb, N = opts.blocks(n)
    Pk = Phi[:, :k].reshape(nb, b, k)

    def apply(dA):
        if all(isinstance(t, SymbolicZero) for t in dA):
            return None
        dD, dE = (
            jnp.zeros(p.shape, p.dtype) if isinstance(t, SymbolicZero) else t
            for t, p in zip(dA, Kb, strict=True)
        )
        return _matmul((dD, dE), Pk).reshape(N, k)

    (lk, Pk_full), (dlam, dPhi) = _subspace_tangents(
        lam, Phi, s, inv, mmul, apply(dKb), apply(dMb), k, opts
    )
    return (lk, Pk_full[:n]), (dlam, dPhi[:n])


_banded_modes.defjvp(_banded_modes_jvp, symbolic_zeros=True)
