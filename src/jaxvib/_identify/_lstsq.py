"""The shared least-squares core: column-equilibrated SVD solve through lineax, with the
rank and conditioning diagnostics every identifier reports."""

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
from jaxtyping import Array, Float, Int

from .._solution import RESULTS

DEFAULT_RCOND = 1e-10


class LstsqSolution(eqx.Module):
    """Solution of Z P = U, with the regressor's singular values (after column scaling)."""

    P: Float[Array, "p c"]
    singular_values: Float[Array, " p"]
    rank: Int[Array, ""]
    condition_number: Float[Array, ""]
    residual_norm: Float[Array, ""]
    column_norms: Float[Array, " p"]
    Vt: Float[Array, "p p"]


def solve(
    Z: Float[Array, "m p"],
    U: Float[Array, "m c"],
    w: Float[Array, " m"] | None = None,
    rcond: float | None = None,
) -> LstsqSolution:
    r"""Least-squares solution of $Z P = U$ (Eq. 7) by SVD, never by normal equations.

    Rows are weighted by sqrt(w); columns are scaled to unit norm before the SVD, so the
    rank decision and the condition number do not depend on units (accelerations and
    displacements differ by omega^2). Singular values below `rcond` times the largest are
    treated as zero (minimum-norm solution in those directions).
    """
    rcond = DEFAULT_RCOND if rcond is None else rcond
    if w is not None:
        sw = jnp.sqrt(w)[:, None]
        Z, U = Z * sw, U * sw
    norms = jnp.linalg.norm(Z, axis=0)
    scale = jnp.where(norms > 0, norms, 1.0)
    Zs = Z / scale[None, :]
    op = lx.MatrixLinearOperator(Zs)
    solver = lx.SVD(rcond=rcond)
    state = solver.init(op, {})
    (_, s, Vt), _ = state
    Ps = jax.vmap(
        lambda u: lx.linear_solve(op, u, solver, state=state, throw=False).value,
        in_axes=1,
        out_axes=1,
    )(U)
    P = Ps / scale[:, None]
    tol = rcond * s[0]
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
        Vt=Vt,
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
    s = jnp.linalg.svd(
        F / jnp.where(norms > 0, norms, 1.0)[None, :], full_matrices=False, compute_uv=False
    )
    return jnp.sum(s > rcond * s[0])
