r"""Least squares from the Gram matrix of the raw columns, for the identifiers whose regressor
and target are fixed linear maps of the raw data $D = [a\ v\ x\ f]$: $Z = D T_Z$, $U = D T_U$
(`ConfigurationSpace` without the symmetric constraint, with or without `known_mass`, and
`StateSpace`). Then $Z^TZ = T_Z^T G T_Z$ and $Z^TU = T_Z^T G T_U$ with $G = D^T W D$, and
the column-scaled normal equations are solved by a symmetric eigendecomposition (the
minimum-norm solution in the directions below the rank threshold, like the SVD core).

The Gram matrix squares the condition number: singular values (square roots of its
eigenvalues) are resolved only down to about $\sqrt{\epsilon} \approx 1.5\times10^{-8}$ of
the largest, so the rank threshold here is `max(rcond, 1e-7)` relative. This is the fast
solver of the Monte Carlo study, where the noise is far above that level.
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._identify import ConfigurationSpace, StateSpace
from .._identify._lstsq import DEFAULT_RCOND
from .._model import StateSpaceModel, StructuralModel
from .._solution import RESULTS

GRAM_RCOND_FLOOR = 1e-7


class GramSolver(eqx.Module):
    """The fixed maps T_Z, T_U (and the force columns) of one identifier and record layout."""

    TZ: jnp.ndarray
    TU: jnp.ndarray
    TF: jnp.ndarray
    known_mass: jnp.ndarray | None
    kind: str = eqx.field(static=True)
    n: int = eqx.field(static=True)
    rcond: float = eqx.field(static=True)


def gram_solver(identifier, layout, B) -> GramSolver | None:
    """The Gram solver for `identifier` on records with raw columns `layout`, or None."""
    offs, start = {}, 0
    for q, w in layout:
        offs[q] = (start, w)
        start += w
    qdim = start
    if "f" not in offs or not all(k in offs for k in ("a", "v", "x")):
        return None
    n = offs["x"][1]
    B = np.asarray(B)

    def pick(name):
        s, w = offs[name]
        T = np.zeros((qdim, w))
        T[s : s + w, :] = np.eye(w)
        return T

    TF = pick("f")
    rc = max(DEFAULT_RCOND if identifier.rcond is None else identifier.rcond, GRAM_RCOND_FLOOR)
    if isinstance(identifier, ConfigurationSpace) and not identifier.symmetric:
        blocks = ("a", "v", "x") if identifier.known_mass is None else ("v", "x")
        TZ = np.concatenate([pick(b) for b in blocks], axis=1)
        TU = TF @ B.T
        km = None
        if identifier.known_mass is not None:
            km = jnp.asarray(identifier.known_mass, dtype=jnp.float64)
            TU = TU - pick("a") @ np.asarray(km).T
        kind = "configuration"
    elif isinstance(identifier, StateSpace):
        TZ = np.concatenate([pick("x"), pick("v"), TF], axis=1)
        TU = pick("a")
        km, kind = None, "state"
    else:
        return None
    return GramSolver(
        TZ=jnp.asarray(TZ),
        TU=jnp.asarray(TU),
        TF=jnp.asarray(TF),
        known_mass=km,
        kind=kind,
        n=n,
        rcond=rc,
    )


def _scaled_eigh(G):
    norms = jnp.sqrt(jnp.clip(jnp.diag(G), 0.0))
    s = jnp.where(norms > 0, norms, 1.0)
    lam, V = jnp.linalg.eigh(G / (s[:, None] * s[None, :]))
    sv = jnp.sqrt(jnp.clip(lam, 0.0))[::-1]  # singular values of the scaled columns, desc.
    return s, lam, V, sv


def solve(gs: GramSolver, G, n_samples, B):
    """(model, result code, stats) of the identifier from the raw Gram matrix G."""
    GZZ = gs.TZ.T @ G @ gs.TZ
    GZU = gs.TZ.T @ G @ gs.TU
    GUU = gs.TU.T @ G @ gs.TU
    s, lam, V, sv = _scaled_eigh(GZZ)
    tol = gs.rcond * sv[0]
    keep = sv[::-1] > tol  # in eigh's ascending order
    inv = jnp.where(keep, 1.0 / jnp.where(keep, lam, 1.0), 0.0)
    Ps = V @ (inv[:, None] * (V.T @ (GZU / s[:, None])))
    P = Ps / s[:, None]
    p = GZZ.shape[0]
    rank = jnp.sum(sv > tol)
    cond = sv[0] / jnp.where(sv[-1] > 0, sv[-1], jnp.finfo(sv.dtype).tiny)
    r2 = jnp.trace(GUU) - 2 * jnp.sum(P * GZU) + jnp.sum(P * (GZZ @ P))
    uu = jnp.trace(GUU)
    resid = jnp.sqrt(jnp.clip(r2, 0.0)) / jnp.where(uu > 0, jnp.sqrt(uu), 1.0)
    n = gs.n
    if gs.kind == "configuration":
        GFF = gs.TF.T @ G @ gs.TF
        _, _, _, svf = _scaled_eigh(GFF)
        forces_ok = jnp.sum(svf > gs.rcond * svf[0]) == GFF.shape[0]
        mats = [P[b * n : (b + 1) * n].T for b in range(P.shape[0] // n)]
        if gs.known_mass is not None:
            mats = [gs.known_mass] + mats
        model = StructuralModel(M=mats[0], C=mats[1], K=mats[2], B=B, check=False)
    else:
        GFF = gs.TF.T @ G @ gs.TF
        _, _, _, svf = _scaled_eigh(GFF)
        forces_ok = jnp.sum(svf > gs.rcond * svf[0]) == GFF.shape[0]
        model = StateSpaceModel(MinvK=-P[:n].T, MinvC=-P[n : 2 * n].T, D1=P[2 * n :].T)
    deficient = RESULTS.where(forces_ok, RESULTS.rank_deficient, RESULTS.dependent_excitations)
    res = RESULTS.where(rank < p, deficient, RESULTS.successful)
    res = RESULTS.where(n_samples >= p, res, RESULTS.not_enough_samples)
    res = RESULTS.where(jnp.all(jnp.isfinite(G)), res, RESULTS.nonfinite_data)
    stats = {
        "rank": rank,
        "condition_number": cond,
        "residual_norm": resid,
        "unknowns": jnp.asarray(p),
        "n_samples": n_samples,
    }
    return model, res, stats
