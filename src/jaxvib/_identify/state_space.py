from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .. import _lstsq
from .._lstsq import finite
from .._measure import GaussianNoise
from .._model import StateSpaceModel
from .._solution import Identification
from . import _noise
from ._diagnose import explain_regression
from ._noise import EstimatedNoise, FitChecks
from ._rows import Rows, as_rows
from .base import AbstractIdentifier


class StateSpace(AbstractIdentifier):
    r"""Least-squares identification in state space, Eqs. (13)-(14):
    $\ddot x^T = [x^T\ \dot x^T\ f^T]\,[-(M^{-1}K)^T; -(M^{-1}C)^T; D_1^T]$.

    Gives $M^{-1}K$, $M^{-1}C$ and the input matrix $D_1 = M^{-1}B$ (n x r) from x, v, a and
    the r applied force channels; r may be 1, provided the single waveform is rich enough
    to excite every mode. Works on `TimeRecord`s and `SteadyStateRecord`s (Eq. 32).

    How many forces: the spring-mass chain and the cantilever beam identify from one force
    at the free end (e.g. a multisine or swept sine). The free-free plane truss needs at
    least three: its zero eigenvalue has geometric multiplicity 3 (rigid-body modes), so
    (A, B) is controllable only when the forces' rigid-body resultants (Fx, Fy, moment)
    are independent; 32 of the 56 three-force placements and 64 of the 70 four-force ones
    qualify, every five-force placement does (the paper's "minimum of five"). Single
    frequency sines never suffice there (the rigid-body motion follows the inputs); use
    [`jaxvib.identifiability`][] to plan.

    **Arguments:**

    - `rcond`: rank threshold relative to the largest singular value after column scaling.
    - `noise`: the noise in the data ([`jaxvib.GaussianNoise`][], or
      [`jaxvib.EstimatedNoise`][] for an unknown relative level): bias-compensated least
      squares, as in [`jaxvib.ConfigurationSpace`][] (here x, v and, with noise on `f`, the
      forces are the noisy regressors; the noise on `a` enters the residual only).
    - `checks`: [`jaxvib.FitChecks`][] thresholds (`poorly_determined`, `inconsistent_fit`).

    Stats and `uncertainty` as for `ConfigurationSpace` (standard errors of M^-1 K, M^-1 C,
    D1 and of the eigenvalues, frequencies and damping ratios).
    """

    rcond: float | None = eqx.field(static=True, default=None)
    noise: GaussianNoise | EstimatedNoise | None = None
    checks: FitChecks = FitChecks()

    def __check_init__(self):
        _noise.check_noise(self.noise, "StateSpace")
        if not isinstance(self.checks, FitChecks):
            raise TypeError("StateSpace: `checks` must be a jaxvib.FitChecks(...).")

    cli_name: ClassVar[str] = "state-space"
    cli_requires: ClassVar[tuple[str, ...]] = ("x", "v", "a", "f")
    gram_sufficient: ClassVar[bool] = True
    stats_keys: ClassVar[tuple[str, ...]] = _lstsq.STATS_KEYS + _noise.STATS_KEYS

    def truth(self, model):
        ss = StateSpaceModel.from_structural(model)
        return {"MinvK": ss.MinvK, "MinvC": ss.MinvC, "D1": ss.D1}

    def estimates(self, solution):
        m = solution.model
        return {"MinvK": m.MinvK, "MinvC": m.MinvC, "D1": m.D1}

    def min_samples(self, n: int, r: int) -> int:
        return 2 * n + r

    def _regression(self, rows: Rows):
        for q in ("x", "v", "a"):
            if getattr(rows, q) is None:
                raise ValueError(
                    f"StateSpace needs x, v and a at every DOF; `{q}` is missing. Use "
                    "Chebyshev() for acceleration-only records."
                )
        n = rows.n
        parts = [rows.x, rows.v]
        labels = [f"x at DOF {i + 1}" for i in range(n)] + [f"v at DOF {i + 1}" for i in range(n)]
        if rows.f is not None:
            parts.append(rows.f)
            labels += [f"force channel {c + 1}" for c in range(rows.f.shape[1])]
        return jnp.concatenate(parts, axis=1), rows.a, rows.w, labels

    def fit(self, data) -> Identification:
        rows = as_rows(data)
        n = rows.n
        r = 0 if rows.f is None else rows.f.shape[1]

        def to_mats(P):
            D1 = P[2 * n :].T if r else jnp.zeros((n, 0))
            return {"MinvK": -P[:n].T, "MinvC": -P[n : 2 * n].T, "D1": D1}

        def to_model(P):
            return StateSpaceModel(**to_mats(P))

        n_samples = jnp.sum(rows.w > 0)

        def base_code(sol):
            forces_ok = (
                None
                if rows.f is None
                else lambda: _lstsq.force_rank(rows.f, rows.w, self.rcond) == r
            )
            return _lstsq.result_code(
                sol, n_samples, finite(rows.x, rows.v, rows.a, rows.f), forces_ok
            )

        sol, nf = _noise.fit(self, data, rows, self._regression, base_code)
        stats = _lstsq.stats(sol, n_samples)
        noise_std = nf.stats.pop("_noise_std")
        stats.update(nf.stats)
        row_names = (
            [("MinvK", k) for k in range(n)]
            + [("MinvC", k) for k in range(n)]
            + [("D1", k) for k in range(r)]
        )
        pnames = [f"{nm}[{j + 1},{k + 1}]" for j in range(n) for nm, k in row_names]
        unc = _noise.uncertainty(
            pnames, sol.P, nf.covariance, nf.biased, to_model, to_mats, noise_std
        )
        return Identification(model=to_model(sol.P), result=nf.result, stats=stats, uncertainty=unc)

    def explain(self, data, solution):
        rows = as_rows(data)
        Z, _, w, labels = self._regression(rows)
        Zw = np.asarray(Z) * np.sqrt(np.asarray(w))[:, None]
        return explain_regression(
            solution,
            rows,
            Zw,
            labels,
            "StateSpace",
            noise_dead=_noise.dofs_at_noise_level(data, rows, self.noise),
            unexplained=_noise.unexplained_dofs(solution, self.checks),
        )
