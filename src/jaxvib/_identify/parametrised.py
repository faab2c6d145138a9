"""Equation-error least squares in the element parameters theta (Eq. 2, linear in theta)."""

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .. import _lstsq
from .._lstsq import finite
from .._model import StructuralModel
from .._parametrised._rank import NULL_SHARE, describe_null_space, null_share
from .._parametrised.assembled import ParametrisedModel
from .._solution import RESULTS, Identification
from ._rows import as_rows
from .base import AbstractIdentifier, describe_failure


class ParametrisedLeastSquares(AbstractIdentifier):
    r"""Least squares in the physical parameters of a [`jaxvib.ParametrisedModel`][].

    Eq. (2), $M\ddot x + C\dot x + Kx = Bf$, is linear in the element parameters:
    $\sum_i \theta_i (M_i \ddot x + C_i \dot x + K_i x) = B f$ at every sample. Stacking
    the n equations of the m samples gives an (mn) x q regression, solved by the same
    column-equilibrated QR + SVD core as `ConfigurationSpace` (`_lstsq.solve`), with q
    unknowns (one per free element parameter) instead of 3n^2. Fixed parameters move to the
    right-hand side.

    **Rank diagnostics:** a free parameter with weight in the regressor's numerical null
    space is *not determined*: its estimate in `stats["theta"]` (and in the model) is NaN,
    the result is `RESULTS.rank_deficient`, and `explain` (raised by `identify(...,
    throw=True)`) names it: "k3 is not determined by the data".

    **Arguments:**

    - `parametrised`: the [`jaxvib.ParametrisedModel`][] (structure, names, free mask; the
      nominal values of the fixed parameters are used as known).
    - `rcond`: relative singular-value threshold of the rank decision (default 1e-10).

    **Stats:** those of `ConfigurationSpace` plus `theta` (all q parameters, NaN where not
    determined), `theta_std` (standard errors from the equation-error residual, 0 for fixed
    parameters; meaningful when the residual is noise; also in `uncertainty["theta"]`),
    `determined` (bool per parameter).

    Not on the CLI (`cli_name = ""`): it needs the parametrised structure.
    """

    parametrised: ParametrisedModel
    rcond: float | None = eqx.field(static=True, default=None)

    cli_name: ClassVar[str] = ""
    gram_sufficient: ClassVar[bool] = False
    stats_keys: ClassVar[tuple[str, ...]] = (
        "residual_norm",
        "rank",
        "unknowns",
        "condition_number",
        "n_samples",
        "singular_values",
        "theta",
        "theta_std",
        "determined",
    )

    def __check_init__(self):
        if not isinstance(self.parametrised, ParametrisedModel):
            raise TypeError(
                "`parametrised` must be a jaxvib.ParametrisedModel (linear in theta), e.g. "
                f"jaxvib.parametrised_chain(), got {type(self.parametrised).__name__}."
            )
        if not any(self.parametrised.free):
            raise ValueError("`parametrised` has no free parameters: free some with with_free().")

    def truth(self, model: StructuralModel) -> dict:
        return {"M": model.M, "C": model.C, "K": model.K}

    def estimates(self, solution: Identification) -> dict:
        m = solution.model
        return {"M": m.M, "C": m.C, "K": m.K}

    def min_samples(self, n: int, r: int) -> int:
        q = len(self.parametrised.free_index)
        return -(-q // n)

    def _regression(self, data):
        rows = as_rows(data)
        pm = self.parametrised
        for q in ("x", "v", "a", "f"):
            if getattr(rows, q) is None:
                raise ValueError(
                    f"ParametrisedLeastSquares needs x, v, a and f at every DOF; `{q}` is "
                    "missing from the record."
                )
        if rows.n != pm.n:
            raise ValueError(
                f"The record has {rows.n} DOFs but `parametrised` has {pm.n}: measure every DOF "
                "of the model."
            )
        Z3 = pm.design(rows.a, rows.v, rows.x)
        free = pm.free_index
        fixed = np.setdiff1d(np.arange(len(pm.names)), free)
        U = rows.forces()
        if fixed.size:
            U = U - Z3[:, :, fixed] @ pm.theta[fixed]
        m, n = rows.x.shape
        Z = Z3[:, :, free].reshape(m * n, free.size)
        return rows, Z, U.reshape(m * n, 1), jnp.repeat(rows.w, n)

    def _scaled(self, Z, w):
        Zw = Z * jnp.sqrt(w)[:, None]
        norms = jnp.linalg.norm(Zw, axis=0)
        return Zw / jnp.where(norms > 0, norms, 1.0)[None, :]

    def fit(self, data) -> Identification:
        pm = self.parametrised
        rows, Z, U, w = self._regression(data)
        rcond = _lstsq.DEFAULT_RCOND if self.rcond is None else self.rcond
        sol = _lstsq.solve(Z, U, w, rcond)
        sv, share, Vt, _ = null_share(self._scaled(Z, w), rcond)
        determined_free = share <= NULL_SHARE
        est = jnp.where(determined_free, sol.P[:, 0], jnp.nan)
        theta = pm.expand(est)
        determined = jnp.ones(len(pm.names), bool).at[pm.free_index].set(determined_free)
        # Standard errors: sigma^2 (Z^T W Z)^-1 through the SVD of the scaled regressor.
        n_rows = jnp.sum(w > 0)
        dof = jnp.maximum(n_rows - Z.shape[1], 1)
        r = (Z @ sol.P - U)[:, 0] * jnp.sqrt(w)
        sigma2 = jnp.sum(r**2) / dof
        scale = jnp.where(sol.column_norms > 0, sol.column_norms, 1.0)
        inv2 = jnp.where(sv > rcond * sv[0], 1.0 / jnp.where(sv > 0, sv, 1.0) ** 2, jnp.inf)
        var = jnp.sum(Vt**2 * inv2[:, None], axis=0) * sigma2 / scale**2
        theta_std = jnp.zeros(len(pm.names)).at[pm.free_index].set(jnp.sqrt(var))
        M, C, K = pm.matrices(theta)
        model = StructuralModel(M=M, C=C, K=K, B=rows.B, check=False)
        n_samples = jnp.sum(rows.w > 0)
        result = _lstsq.result_code(sol, n_rows, finite(rows.x, rows.v, rows.a, rows.f))
        result = RESULTS.where(
            jnp.all(determined_free) | (result != RESULTS.successful),
            result,
            RESULTS.rank_deficient,
        )
        stats = _lstsq.stats(sol, n_samples)
        stats.update(theta=theta, theta_std=theta_std, determined=determined)
        return Identification(
            model=model, result=result, stats=stats, uncertainty={"theta": theta_std}
        )

    def explain(self, data, solution: Identification) -> str:
        pm = self.parametrised
        _, Z, _, w = self._regression(data)
        rcond = _lstsq.DEFAULT_RCOND if self.rcond is None else self.rcond
        s, _, Vt, null = null_share(self._scaled(Z, w), rcond)
        hints = describe_null_space(pm.free_names, s, Vt, null)
        if hints:
            hints.append(
                "Excite the elements involved (their springs must stretch, their masses "
                "accelerate, their dashpots move), or fix them with `with_free`."
            )
        return describe_failure(solution, None, "ParametrisedLeastSquares", hints)
