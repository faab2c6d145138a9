"""Lowest undamped modes of (K, M) with exact eigenvalue and eigenvector derivatives."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap
from jax.custom_derivatives import SymbolicZero

from .. import _linalg

# Eigenvalue pairs closer than this (relative to the largest) are treated as repeated:
# the eigenvector derivative within their subspace is not defined and is set to zero.
_REPEATED = 1e-10
_SERIES_TOL = 1e-10
_SQRT_EPS = 2.0**-26


def _all_modes(K, M):
    # M^{-1/2} from the eigendecomposition of M (symmetric positive definite), then the
    # standard symmetric problem; Phi is M-orthonormal. Only LAPACK calls of _linalg, so
    # this runs one matrix at a time under vmap.
    d, U = _linalg.eigh((M + M.T) / 2)
    Mh = (U / jnp.sqrt(d)[None, :]) @ U.T
    Kt = Mh @ K @ Mh
    lam, V = _linalg.eigh((Kt + Kt.T) / 2)
    return lam, Mh @ V


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def lowest_modes(K, M, k: int):
    r"""The k lowest eigenpairs of $K\phi = \lambda M\phi$: `(lam, Phi)`, lam ascending
    (rad^2/s^2), Phi (n x k) with $\Phi^T M\Phi = I$.

    Derivatives (forward mode, exact, from all n modes):
    $d\lambda_j = \phi_j^T(dK - \lambda_j dM)\phi_j$ and
    $d\phi_j = \sum_{i\ne j}\phi_i\,\frac{\phi_i^T(dK-\lambda_j dM)\phi_j}{\lambda_j-\lambda_i}
    - \tfrac12\phi_j\,\phi_j^T dM\phi_j$. Within a repeated eigenvalue the eigenvector is
    not differentiable; those terms are dropped (set to zero) instead of returning inf.
    """
    lam, Phi = _all_modes(K, M)
    return lam[:k], Phi[:, :k]


@lowest_modes.defjvp
def _lowest_modes_jvp(k, primals, tangents):
    K, M = primals
    dK, dM = tangents
    lam, Phi = _all_modes(K, M)
    lk, Pk = lam[:k], Phi[:, :k]
    A = Phi.T @ (dK @ Pk)
    B = Phi.T @ (dM @ Pk)
    G = A - B * lk[None, :]
    dlam = jnp.diagonal(G[:k, :k])
    diff = lk[None, :] - lam[:, None]  # lambda_j - lambda_i, (n, k)
    sep = jnp.abs(diff) > _REPEATED * jnp.max(jnp.abs(lam))
    coef = jnp.where(sep, G / jnp.where(sep, diff, 1.0), 0.0)
    j = jnp.arange(k)
    coef = coef.at[j, j].set(-0.5 * B[j, j])
    return (lk, Pk), (dlam, Phi @ coef)


def mac(a, b):
    r"""Modal assurance criterion between the columns of a (p x k) and b (p x l):
    $|a_i^T b_j|^2 / (a_i^T a_i\, b_j^T b_j)$, a (k x l) matrix in [0, 1].

    (A private helper; a public `jaxvib.mac` is planned by the subspace identifier.)"""
    num = (a.T @ b) ** 2
    den = jnp.sum(a * a, axis=0)[:, None] * jnp.sum(b * b, axis=0)[None, :]
    return num / jnp.where(den > 0, den, 1.0)


class DenseModes(eqx.Module):
    """All n modes by two dense symmetric eigendecompositions; the k lowest returned, with
    exact derivatives from the full modal set. For models up to a few hundred DOFs."""

    def __call__(self, K, M, k: int):
        return lowest_modes(K, M, k)


def subspace_sizes(n: int, k: int, guard: int | None, block: int | None) -> tuple[int, int]:
    """(converged vectors + guard vectors, iterated block size) of a subspace iteration for
    the k lowest of n modes (shared by `SubspaceModes` and `BandedModes`)."""
    g = max(8, k // 2) if guard is None else guard
    s = min(n, k + g)
    b = min(n, s + 10 if block is None else block)
    if b < s:
        raise ValueError(f"`block` must be at least k + guard = {s}, got {b}.")
    return s, b


class SubspaceModes(eqx.Module):
    r"""The k lowest modes only, by shift-invert subspace iteration (Bathe's method),
    for large models.

    One Cholesky factorisation of $K_s = K + sM$, then block iterations $Y = K_s^{-1} M X$ with a
    Rayleigh-Ritz step until none of the k + `guard` lowest (M-normalised) Ritz vectors
    changes by more than `tol` in the M-norm. The start block is a fixed pseudo-random matrix (key 0: deterministic).

    **Derivatives** are exact without the other modes: the components of $d\phi_j$ on the
    k + `guard` converged modes come from the modal formula, the rest from the series
    $-(K_s - \mu_j M)^{-1} = -\sum_p \mu_j^p (K_s^{-1}M)^p K_s^{-1}$ on the complement of
    those modes ($\mu_j = \lambda_j + s$), which converges with ratio
    $\lambda_j/\lambda_{k+\text{guard}+1}$; summed until a term is below 1e-10 of the sum.

    **Arguments:** `guard` (extra converged modes, default max(8, k/2)), `block` (block
    size, default k + guard + 10), `tol` (1e-8: the rounding floor of the vectors of a
    1000-DOF beam is about 1e-10), `max_iter` (500), `shift` (s in rad^2/s^2; default
    None: $s = \sqrt{\epsilon}\,\mathrm{tr}K/\mathrm{tr}M$, a few millionths of the mean
    eigenvalue, so $K + sM$ is positive definite also for free-free models with
    rigid-body modes, which then come first with eigenvalues ~0; small against the
    eigenvalues that set the convergence, so fixed models converge as with s = 0).
    """

    guard: int | None = eqx.field(static=True, default=None)
    block: int | None = eqx.field(static=True, default=None)
    tol: float = eqx.field(static=True, default=1e-8)
    max_iter: int = eqx.field(static=True, default=500)
    shift: float | None = eqx.field(static=True, default=None)

    def sizes(self, n: int, k: int) -> tuple[int, int]:
        return subspace_sizes(n, k, self.guard, self.block)

    def __call__(self, K, M, k: int):
        return _subspace_modes(K, M, k, self)


def _cho_plain(L, Y):
    return _linalg.solve_upper_t(L, _linalg.solve_lower(L, Y))


@custom_vmap
def _cho_cols(L, Y):
    return _cho_plain(L, Y)


@_cho_cols.def_vmap
def _cho_cols_rule(axis_size, in_batched, L, Y):
    # The derivative series and jacfwd batch the right-hand sides only (one factor L, many
    # tangents): one LAPACK call with the batch folded into the columns instead of
    # `axis_size` narrow ones. A batched L (vmap over models) goes one matrix at a time.
    l_batched, y_batched = in_batched
    if l_batched:
        out = jax.vmap(_cho_plain, in_axes=(0, 0 if y_batched else None))(L, Y)
    else:
        n = Y.shape[1]
        cols = jnp.moveaxis(Y, 0, -1).reshape(n, -1)
        out = jnp.moveaxis(_cho_cols(L, cols).reshape(Y.shape[1:] + (axis_size,)), -1, 0)
    return out, True


@jax.custom_jvp
def _cho_solve(L, Y):
    r"""$(LL^T)^{-1}Y$ for a lower Cholesky factor L and Y of shape (n,) or (n, c)."""
    return _cho_cols(L, Y)


@_cho_solve.defjvp
def _cho_solve_jvp(primals, tangents):
    return jax.jvp(_cho_plain, primals, tangents)


def _subspace_primal(K, M, k, opts):
    n = K.shape[0]
    if opts.shift is None:
        s = _SQRT_EPS * jnp.trace(K) / jnp.trace(M)
    else:
        s = jnp.asarray(opts.shift, dtype=K.dtype)
    Ks = K + s * M
    L = _linalg.cholesky((Ks + Ks.T) / 2)

    def inv(y):
        return _cho_solve(L, y)

    mu, X, it = _subspace_iterate(n, lambda x: M @ x, inv, k, opts)
    return mu - s, X, s, inv, it


def _subspace_iterate(n, mmul, inv, k, opts):
    """Shift-invert block iteration with Rayleigh-Ritz steps, for any representation of
    M (`mmul(X)` = M X) and of the shifted stiffness (`inv(Y)` = Ks^-1 Y): the k + guard
    lowest Ritz values of Ks (shifted eigenvalues) and M-orthonormal vectors."""
    s_count, b = opts.sizes(n, k)
    X0 = jax.random.normal(jax.random.key(0), (n, b))

    def ritz(X):
        MX = mmul(X)
        Y = inv(MX)
        # Orthonormal basis Q = Y R^-1 of the block (from a random start, or a block close
        # to n, the columns of Y are numerically dependent and Y^T M Y is singular), and
        # the projected stiffness from Ks Q = M X R^-1 (Bathe's form: no product with Ks,
        # whose large entries cancel in the low modes; a 1000-DOF beam keeps ~1e-7 relative
        # error in omega_1 from Q^T Ks Q, this form is at rounding once R is well conditioned).
        Q, R = _linalg.qr(Y)
        KsQ = _linalg.solve_lower(R.T, MX.T).T
        mu, V = _all_modes(Q.T @ KsQ, Q.T @ mmul(Q))
        return mu, Q @ V

    def change(X, X_old):
        # M-norm of the change of each of the k + guard lowest Ritz vectors (signs aligned).
        Xs, Xo = X[:, :s_count], X_old[:, :s_count]
        sign = jnp.sign(jnp.sum(Xs * mmul(Xo), axis=0))
        D = Xs - Xo * sign[None, :]
        return jnp.max(jnp.sqrt(jnp.abs(jnp.sum(D * mmul(D), axis=0))))

    def cond(state):
        it, _, X, X_old = state
        return (it < opts.max_iter) & (change(X, X_old) > opts.tol)

    def body(state):
        it, _, X, _ = state
        mu, X_new = ritz(X)
        return it + 1, mu, X_new, X

    mu0, X1 = ritz(X0)
    mu1, X2 = ritz(X1)
    it, mu, X, _ = jax.lax.while_loop(cond, body, (jnp.asarray(2), mu1, X2, X1))
    return mu[:s_count], X[:, :s_count], it


@functools.partial(jax.custom_jvp, nondiff_argnums=(2, 3))
def _subspace_modes(K, M, k, opts):
    lam, Phi, _, _, _ = _subspace_primal(K, M, k, opts)
    return lam[:k], Phi[:, :k]


def _subspace_modes_jvp(k, opts, primals, tangents):
    K, M = primals
    # Symbolic zeros: a fixed mass (stiffness-only updating) or stiffness costs nothing.
    dK, dM = (None if isinstance(t, SymbolicZero) else t for t in tangents)
    lam, Phi, s, inv, _ = _subspace_primal(K, M, k, opts)
    Pk = Phi[:, :k]
    dKP = None if dK is None else dK @ Pk
    dMP = None if dM is None else dM @ Pk
    return _subspace_tangents(lam, Phi, s, inv, lambda x: M @ x, dKP, dMP, k, opts)


def _subspace_tangents(lam, Phi, s, inv, mmul, dKP, dMP, k, opts):
    """(primal, tangent) of the k lowest modes from the converged k + guard ones, given
    dK Phi_k and dM Phi_k (None: a symbolic zero)."""
    lk, Pk = lam[:k], Phi[:, :k]
    if dKP is None and dMP is None:
        return (lk, Pk), (jnp.zeros_like(lk), jnp.zeros_like(Pk))
    r = 0.0 if dKP is None else dKP
    r = r if dMP is None else r - dMP * lk[None, :]  # (dK - lambda_j dM) phi_j
    r = jnp.broadcast_to(r, Pk.shape)
    G = Phi.T @ r  # on the converged modes
    B = jnp.zeros_like(G) if dMP is None else Phi.T @ dMP
    dlam = jnp.diagonal(G[:k, :k])
    diff = lk[None, :] - lam[:, None]
    sep = jnp.abs(diff) > _REPEATED * jnp.max(jnp.abs(lam))
    coef = jnp.where(sep, G / jnp.where(sep, diff, 1.0), 0.0)
    j = jnp.arange(k)
    coef = coef.at[j, j].set(-0.5 * B[j, j])
    MPhi = mmul(Phi)

    def project(t):  # onto the M-orthogonal complement of the converged modes
        return t - Phi @ (MPhi.T @ t)

    mu = lk + s
    t0 = project(inv(r - MPhi @ G))

    def cond(state):
        p, t, y = state
        return (p < opts.max_iter) & (jnp.max(jnp.abs(t)) > _SERIES_TOL * jnp.max(jnp.abs(y)))

    def body(state):
        p, t, y = state
        t = project(inv(mmul(t))) * mu[None, :]
        return p + 1, t, y + t

    _, _, y = jax.lax.while_loop(cond, body, (jnp.asarray(0), t0, t0))
    return (lk, Pk), (dlam, Phi @ coef - y)


_subspace_modes.defjvp(_subspace_modes_jvp, symbolic_zeros=True)
