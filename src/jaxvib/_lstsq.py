"""The shared least-squares core: column-equilibrated QR + SVD solve, with the rank and
conditioning diagnostics every identifier reports."""

import equinox as eqx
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

    Rows are weighted by sqrt(w); columns are scaled to unit norm first, so the rank
    decision and the condition number do not depend on units (accelerations and
    displacements differ by omega^2). For m > p one Householder QR of $[Z_s\ U]$ gives
    $Z_s = Q R_{11}$ and $Q^T U = R_{12}$, and the p x p triangle $R_{11}$ has the singular
    values of $Z_s$ (the R-SVD: the m x p SVD is never formed). Singular values below
    `rcond` times the largest count as zero (minimum-norm solution in those directions).
    """
    rcond = DEFAULT_RCOND if rcond is None else rcond
    if w is not None:
        sw = jnp.sqrt(w)[:, None]
        Z, U = Z * sw, U * sw
    norms = jnp.linalg.norm(Z, axis=0)
    scale = jnp.where(norms > 0, norms, 1.0)
    Zs = Z / scale[None, :]
    m, p = Zs.shape
    if m > p:
        R = _linalg.qr_r(jnp.concatenate([Zs, U], axis=1))
        R11, R12 = R[:p, :p], R[:p, p:]
    else:
        R11, R12 = Zs, U
    Ur, s, Vt = _linalg.svd(R11)
    tol = rcond * s[0]
    inv = jnp.where(s > tol, 1.0 / jnp.where(s > tol, s, 1.0), 0.0)
    Ps = Vt.T @ (inv[:, None] * (Ur.T @ R12))
    P = Ps / scale[:, None]
    rank = jnp.sum(s > tol)
    cond = s[0] / jnp.where(s[-1] > 0, s[-1], jnp.finfo(s.dtype).tiny)
    resid = jnp.linalg.norm(Z @ P - U) / jnp.where(jnp.linalg.norm(U) > 0, jnp.linalg.norm(U), 1.0)
    return LstsqSolution(
        P=P,
        singular_values=s,
        rank=rank,
        condition_number=cond,
        residual_norm=resid,
        column_norms=norms,
    )


def result_code(sol: LstsqSolution, n_samples, data_finite, forces_ok=None) -> RESULTS:
    """Failure codes in priority order: non-finite data, too few samples, rank deficiency
    (reported as dependent excitations when the force channels are dependent). Dependent
    forces with a full-rank regressor (possible with symmetric or known-mass models) are
    not a failure: the solution is unique."""
    # Unknowns are the columns of Z (with m < p the SVD has only m singular values).
    p = sol.column_norms.shape[0]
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
