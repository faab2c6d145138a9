from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .. import _lstsq
from .._lstsq import finite
from .._model import StateSpaceModel
from .._solution import Identification
from ._diagnose import explain_regression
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

    **Arguments:** `rcond` (rank threshold relative to the largest singular value after
    column scaling).
    """

    rcond: float | None = eqx.field(static=True, default=None)

    cli_name: ClassVar[str] = "state-space"
    cli_requires: ClassVar[tuple[str, ...]] = ("x", "v", "a", "f")
    gram_sufficient: ClassVar[bool] = True
    stats_keys: ClassVar[tuple[str, ...]] = _lstsq.STATS_KEYS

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
        Z, U, w, _ = self._regression(rows)
        sol = _lstsq.solve(Z, U, w, self.rcond)
        P = sol.P
        r = 0 if rows.f is None else rows.f.shape[1]
        D1 = P[2 * n :].T if r else jnp.zeros((n, 0))
        model = StateSpaceModel(MinvK=-P[:n].T, MinvC=-P[n : 2 * n].T, D1=D1)
        n_samples = jnp.sum(rows.w > 0)
        forces_ok = None if rows.f is None else _lstsq.force_rank(rows.f, rows.w, self.rcond) == r
        result = _lstsq.result_code(
            sol, n_samples, finite(rows.x, rows.v, rows.a, rows.f), forces_ok
        )
        return Identification(model=model, result=result, stats=_lstsq.stats(sol, n_samples))

    def explain(self, data, solution):
        rows = as_rows(data)
        Z, _, w, labels = self._regression(rows)
        Zw = np.asarray(Z) * np.sqrt(np.asarray(w))[:, None]
        return explain_regression(solution, rows, Zw, labels, "StateSpace")
