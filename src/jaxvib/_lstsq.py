"""The shared least-squares core: column-equilibrated QR + SVD solve, with the rank and
conditioning diagnostics every identifier reports."""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from . import _linalg
from ._solution import RESULTS

DEFAULT_RCOND = 1e-10
# The keys of `stats(...)`: every identifier built on this core guarantees them.
STATS_KEYS = (
    "residual_norm",
    "rank",
    "unknowns",
    "condition_number",
    "n_samples",
    "singular_values",
)


class LstsqSolution(eqx.Module):
    """Solution of Z P = U, with the regressor's singular values (after column scaling)."""

    P: Float[Array, "p c"]
    singular_values: Float[Array, " p"]
    rank: Int[Array, ""]
    condition_number: Float[Array, ""]
    residual_norm: Float[Array, ""]
    column_norms: Float[Array, " p"]


def solve(
    Z: Float[Array, "m p"],
    U: Float[Array, "m c"],
    w: Float[Array, " m"] | None = None,
    rcond: float | None = None,
) -> LstsqSolution:
    r"""Least-squares solution of $Z P = U$ (Eq. 7) by QR and SVD, never by normal equations.

    Rows are weighted by sqrt(w); columns are scaled to unit norm, so the rank decision and
    the condition number do not depend on units (accelerations and displacements differ by
    omega^2). For m > p one Householder QR of $[Z\ U] = Q [R_{11}\ R_{12};\ 0\ R_{22}]$
    gives everything: Householder QR commutes with column scaling, so the column norms of
    Z are those of $R_{11}$ and the scaled triangle $R_{11} D^{-1}$ has the singular values
    of $Z D^{-1}$ (the R-SVD: the m x p SVD is never formed); the residual is
    $\|R_{12} - R_{11} P\|^2 + \|R_{22}\|^2$. So the m rows are read once, by LAPACK.
    Singular values below `rcond` times the largest count as zero (minimum-norm solution
    in those directions).
    """
    rcond = DEFAULT_RCOND if rcond is None else rcond
    m, p = Z.shape
    A = jnp.concatenate([Z, U], axis=1)
    if w is not None:
        A = A * jnp.sqrt(w)[:, None]
    if m >= p:
        R = _linalg.qr_r(A)
        R11, R12, R22 = R[:p, :p], R[:p, p:], R[p:, p:]
    else:
        R11, R12, R22 = A[:, :p], A[:, p:], jnp.zeros((0, U.shape[1]), A.dtype)
    norms = jnp.linalg.norm(R11, axis=0)
    scale = jnp.where(norms > 0, norms, 1.0)
    R11s = R11 / scale[None, :]
    s = _linalg.svdvals(R11s)
    tol = rcond * s[0]
    # Full rank (the common case): a triangular solve. Rank deficient: the minimum-norm
    # solution from the SVD, computed only then (also under vmap, see `_linalg.lazy_cond`).
    if m >= p:
        Ps = _linalg.lazy_cond(s[-1] <= tol, _min_norm, _triangular, R11s, R12, tol)
    else:  # fewer rows than unknowns: always deficient
        Ps = _min_norm(R11s, R12, tol)
    P = Ps / scale[:, None]
    rank = jnp.sum(s > tol)
    cond = s[0] / jnp.where(s[-1] > 0, s[-1], jnp.finfo(s.dtype).tiny)
    unorm = jnp.sqrt(jnp.sum(R12**2) + jnp.sum(R22**2))
    resid = jnp.sqrt(jnp.sum((R12 - R11s @ Ps) ** 2) + jnp.sum(R22**2))
    resid = resid / jnp.where(unorm > 0, unorm, 1.0)
    return LstsqSolution(
        P=P,
        singular_values=s,
        rank=rank,
        condition_number=cond,
        residual_norm=resid,
        column_norms=norms,
    )


def _triangular(R11, R12, tol):
    del tol
    return _linalg.solve_upper(R11, R12)


def _min_norm(R11, R12, tol):
    Ur, s, Vt = _linalg.svd(R11)
    inv = jnp.where(s > tol, 1.0 / jnp.where(s > tol, s, 1.0), 0.0)
    return Vt.T @ (inv[:, None] * (Ur.T @ R12))


def result_code(sol: LstsqSolution, n_samples, data_finite, forces_ok=None) -> RESULTS:
    """Failure codes in priority order: non-finite data, too few samples, rank deficiency
    (reported as dependent excitations when the force channels are dependent). Dependent
    forces with a full-rank regressor (possible with symmetric or known-mass models) are
    not a failure: the solution is unique.

    `forces_ok` may be a boolean or a function returning one (e.g.
    `lambda: force_rank(f) == r`); a function is evaluated only when the regressor is
    rank deficient (`lax.cond`), so a successful identification skips that SVD."""
    # Unknowns are the columns of Z (with m < p the SVD has only m singular values).
    p = sol.column_norms.shape[0]
    if callable(forces_ok):
        # closure_convert: the function's closed-over arrays become operands, so that
        # `_linalg.cond` can keep the branch under vmap too.
        fn, consts = jax.closure_convert(forces_ok)
        forces_ok = _linalg.lazy_cond(sol.rank < p, fn, lambda *_: jnp.array(True), *consts)
    deficient = RESULTS.rank_deficient
    if forces_ok is not None:
        deficient = RESULTS.where(forces_ok, deficient, RESULTS.dependent_excitations)
    res = RESULTS.where(sol.rank < p, deficient, RESULTS.successful)
    res = RESULTS.where(n_samples >= p, res, RESULTS.not_enough_samples)
    return RESULTS.where(data_finite, res, RESULTS.nonfinite_data)


def finite(*xs):
    """True (a JAX bool) when every given array (None skipped) is finite."""
    ok = jnp.array(True)
    for x in xs:
        if x is not None:
            ok = ok & jnp.all(jnp.isfinite(x))
    return ok


def stats(sol: LstsqSolution, n_samples) -> dict:
    return {
        "residual_norm": sol.residual_norm,
        "rank": sol.rank,
        "unknowns": jnp.asarray(sol.column_norms.shape[0]),
        "condition_number": sol.condition_number,
        "n_samples": jnp.asarray(n_samples),
        "singular_values": sol.singular_values,
    }


def force_rank(F: Float[Array, "m r"], w=None, rcond: float | None = None) -> Int[Array, ""]:
    """Numerical rank of the force channels (after column scaling)."""
    rcond = DEFAULT_RCOND if rcond is None else rcond
    if w is not None:
        F = F * jnp.sqrt(w)[:, None]
    norms = jnp.linalg.norm(F, axis=0)
    s = _linalg.svdvals(F / jnp.where(norms > 0, norms, 1.0)[None, :])
    return jnp.sum(s > rcond * s[0])
