"""A toy identifier added the way the architecture page says (one file, one registry line
in helpers.IDENTIFIERS): ridge-regularised configuration-space least squares.

It is deliberately small and uses the normal equations (fine for a toy, with unit-norm
columns and a tiny ridge): min_P ||W^(1/2)(Z P - U)||^2 + ridge ||P_s||^2 over the
column-scaled unknowns P_s, with Z = [a v x] and U = f B^T. It depends on the data only
through the Gram matrix of [a v x f], so it declares `gram_sufficient`.
"""

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp

import jaxvib as jv
from jaxvib import _linalg


class RidgeConfigurationSpace(jv.AbstractIdentifier):
    ridge: float = eqx.field(static=True, default=1e-13)

    cli_name: ClassVar[str] = "toy-ridge"
    cli_requires: ClassVar[tuple[str, ...]] = ("x", "v", "a", "f")
    gram_sufficient: ClassVar[bool] = True
    stats_keys: ClassVar[tuple[str, ...]] = ("residual_norm", "n_samples")

    def fit(self, data) -> jv.Identification:
        recs = list(data) if isinstance(data, tuple | list) else [data]
        for rec in recs:
            rec.require("x", "v", "a", "f", who="RidgeConfigurationSpace")
        Z = jnp.concatenate([jnp.concatenate([r.a, r.v, r.x], axis=1) for r in recs])
        U = jnp.concatenate([r.forces for r in recs])
        w = jnp.concatenate([jnp.ones(r.m) if r.weights is None else r.weights for r in recs])
        n = recs[0].n
        sw = jnp.sqrt(w)[:, None]
        Zw, Uw = Z * sw, U * sw
        norms = jnp.linalg.norm(Zw, axis=0)
        scale = jnp.where(norms > 0, norms, 1.0)
        Zs = Zw / scale[None, :]
        G = Zs.T @ Zs + self.ridge * jnp.eye(3 * n)
        P = _linalg.solve(G, Zs.T @ Uw) / scale[:, None]
        M, C, K = (P[b * n : (b + 1) * n].T for b in range(3))
        model = jv.StructuralModel(M=M, C=C, K=K, B=recs[0].B, check=False)
        resid = jnp.linalg.norm(Zw @ P - Uw) / jnp.linalg.norm(Uw)
        n_samples = jnp.sum(w > 0)
        ok = jnp.isfinite(resid) & (jnp.min(norms) > 0)
        result = jv.RESULTS.where(ok, jv.RESULTS.successful, jv.RESULTS.rank_deficient)
        result = jv.RESULTS.where(
            n_samples >= self.min_samples(n, 0), result, jv.RESULTS.not_enough_samples
        )
        stats = {"residual_norm": resid, "n_samples": n_samples}
        return jv.Identification(model=model, result=result, stats=stats)

    def min_samples(self, n: int, r: int) -> int:
        return 3 * n

    def truth(self, model):
        return {"M": model.M, "C": model.C, "K": model.K}

    def estimates(self, solution):
        m = solution.model
        return {"M": m.M, "C": m.C, "K": m.K}
