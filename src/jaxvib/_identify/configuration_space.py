import math
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .. import _lstsq
from .._checks import as_float, check_positive_definite, check_square, check_symmetric
from .._lstsq import finite
from .._model import StructuralModel
from .._solution import Identification
from ._diagnose import explain_regression
from ._regression import symmetric_design, symmetric_unpack
from ._rows import Rows, as_rows
from .base import AbstractIdentifier


class ConfigurationSpace(AbstractIdentifier):
    r"""Least-squares identification of M, C, K in configuration space, Eqs. (2)-(8).

    Each sample gives one row $[\ddot x^T\ \dot x^T\ x^T][M; C; K]^T = f^T$ (forces in DOF
    space, $f = B u$); stacking m rows gives $ZP = U$, solved by QR and SVD (`_lstsq.solve`)
    (never normal equations). Works on `TimeRecord`s and on `SteadyStateRecord`s (whose
    sine and cosine amplitudes give the rows of Eqs. 25-28 or 30-31).

    Identifiability needs rank(Z) = 3n: every DOF must respond and n independent force
    patterns must act, unless the mass is known (the paper's Ref. 7).

    **Arguments:**

    - `symmetric`: estimate M, C, K constrained symmetric (n(n+1)/2 unknowns each): fewer
      unknowns, exactly symmetric results, smaller error under noise.
    - `known_mass`: a known n x n mass matrix; then only C and K are estimated, and fewer
      force channels than DOFs suffice.
    - `rcond`: singular values below `rcond` times the largest (after column scaling) count
      as zero in the rank decision.
    """

    symmetric: bool = eqx.field(static=True, default=False)
    known_mass: jnp.ndarray | None = None
    rcond: float | None = eqx.field(static=True, default=None)

    cli_name: ClassVar[str] = "configuration-space"
    cli_requires: ClassVar[tuple[str, ...]] = ("x", "v", "a", "f")
    gram_sufficient: ClassVar[bool] = True
    stats_keys: ClassVar[tuple[str, ...]] = _lstsq.STATS_KEYS

    def truth(self, model):
        return {"M": model.M, "C": model.C, "K": model.K}

    def estimates(self, solution):
        m = solution.model
        return {"M": m.M, "C": m.C, "K": m.K}

    def min_samples(self, n: int, r: int) -> int:
        blocks = 2 if self.known_mass is not None else 3
        if self.symmetric:  # n equations per sample, n(n+1)/2 unknowns per matrix
            return math.ceil(blocks * (n * (n + 1) // 2) / n)
        return blocks * n

    def __check_init__(self):
        if self.known_mass is not None:
            M = as_float(self.known_mass, "known_mass")
            check_square(M, "known_mass")
            check_symmetric(M, "known_mass")
            check_positive_definite(M, "known_mass")

    def _regression(self, rows: Rows):
        if rows.f is None:
            raise ValueError(
                "ConfigurationSpace needs the applied forces `f` in the record: a free "
                "response fixes M, C, K only up to a common scale (use FreeForced)."
            )
        for q in ("x", "v", "a"):
            if getattr(rows, q) is None:
                raise ValueError(
                    f"ConfigurationSpace needs x, v and a at every DOF; `{q}` is missing. "
                    "Use Chebyshev() for acceleration-only records."
                )
        n = rows.n
        U = rows.forces()
        names = ("M", "C", "K")
        blocks = [rows.a, rows.v, rows.x]
        if self.known_mass is not None:
            M = jnp.asarray(self.known_mass, dtype=jnp.float64)
            if M.shape != (n, n):
                raise ValueError(f"`known_mass` must be {n} x {n} to match the record.")
            U = U - rows.a @ M.T
            names, blocks = names[1:], blocks[1:]
        if self.symmetric:
            Z = symmetric_design(blocks, n)
            iu = np.triu_indices(n)
            labels = [f"{nm}[{i + 1},{j + 1}]" for nm in names for i, j in zip(*iu, strict=True)]
            w = jnp.repeat(rows.w, n)
            return Z, U.reshape(-1, 1), w, labels
        qn = {"M": "a", "C": "v", "K": "x"}
        labels = [f"{qn[nm]} at DOF {i + 1}" for nm in names for i in range(n)]
        return jnp.concatenate(blocks, axis=1), U, rows.w, labels

    def fit(self, data) -> Identification:
        rows = as_rows(data)
        n = rows.n
        Z, U, w, _ = self._regression(rows)
        sol = _lstsq.solve(Z, U, w, self.rcond)
        nb = 2 if self.known_mass is not None else 3
        if self.symmetric:
            npar = n * (n + 1) // 2
            mats = [symmetric_unpack(sol.P[b * npar : (b + 1) * npar, 0], n) for b in range(nb)]
        else:
            mats = [sol.P[b * n : (b + 1) * n].T for b in range(nb)]
        if self.known_mass is not None:
            mats = [jnp.asarray(self.known_mass, dtype=jnp.float64)] + mats
        M, C, K = mats
        # Identified matrices need not be symmetric or definite (noise, gyroscopic systems).
        model = StructuralModel(M=M, C=C, K=K, B=rows.B, check=False)
        n_samples = jnp.sum(rows.w > 0)
        result = _lstsq.result_code(
            sol,
            n_samples * (n if self.symmetric else 1),
            finite(rows.x, rows.v, rows.a, rows.f),
            _lstsq.force_rank(rows.f, rows.w, self.rcond) == rows.f.shape[1],
        )
        return Identification(model=model, result=result, stats=_lstsq.stats(sol, n_samples))

    def explain(self, data, solution):
        rows = as_rows(data)
        Z, _, w, labels = self._regression(rows)
        Zw = np.asarray(Z) * np.sqrt(np.asarray(w))[:, None]
        return explain_regression(
            solution,
            rows,
            Zw,
            labels,
            "ConfigurationSpace",
            needs_forces=None if self.known_mass is not None else rows.n,
        )
