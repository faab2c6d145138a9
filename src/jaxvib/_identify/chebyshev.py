from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .. import _linalg, _lstsq
from .._checks import quantity_arg
from .._lstsq import finite
from .._model import StateSpaceModel
from .._record import TimeRecord
from .._solution import RESULTS, Identification, failure
from . import _chebyshev as cheb
from ._diagnose import explain_regression
from ._rows import Rows
from .base import AbstractIdentifier

_QUANTITIES = ("acceleration", "velocity", "displacement")  # internal names
_FIELD = {"acceleration": "a", "velocity": "v", "displacement": "x"}
_LONG = {v: k for k, v in _FIELD.items()}


def _short_quantity(q):
    # `quantity` is "a", "v" or "x" (the long names keep working, with a warning).
    if q is None or not isinstance(q, str):
        return q
    if q in _LONG:
        return q
    return quantity_arg(q, where="Chebyshev", allowed=("a", "v", "x"))


# Singular values of the identified M^-1 K below this fraction of the largest count as
# zero when Eqs. (20)-(21) are solved for the initial conditions (rigid-body modes).
DEFAULT_IC_RCOND = 1e-8
# The direct series fit holds the m x N basis and its QR factor (about three copies).
_BASIS_COPIES = 3
# Above this basis size the series fit and the regression stream over blocks of
# BLOCK_ROWS samples (memory O(BLOCK_ROWS N + N^2)); the streamed work, m N^2 multiply-adds
# for the series, is refused above MAX_STREAMED_WORK (hours on a laptop) with a message.
BLOCKED_ABOVE_GB = 0.5
BLOCK_ROWS = 4096
MAX_STREAMED_WORK = 2e12


class _Setup(eqx.Module):
    """Everything the regression of Eq. (19) needs, built from one record."""

    Z: jnp.ndarray
    U: jnp.ndarray
    w: jnp.ndarray
    series: cheb.SeriesFit
    x0: jnp.ndarray | None  # known directly from the series (when not from Eqs. 20-21)
    v0: jnp.ndarray | None
    y: jnp.ndarray  # displacement-like regressor (for diagnostics)
    y1: jnp.ndarray  # velocity-like regressor
    a: jnp.ndarray


class Chebyshev(AbstractIdentifier):
    r"""Orthogonal-polynomial identification, Eqs. (15)-(21): from accelerations (or
    velocities, or displacements) and forces only.

    The measured channel is expanded on Chebyshev polynomials $T_0..T_{N-1}$ of
    $\tau = (2t - t_0 - t_1)/(t_1 - t_0)$, fitted by least squares to the samples
    (Eq. 15, $\ddot x = P_1 T$). The series is integrated exactly by the recurrence
    ($\int T_r$ involves $T_{r+1}$ and $T_{r-1}$; times $h/2$ for the time map), giving
    $\dot x = y_1 + c'$ and $x = y + c'(t - t_0) + c''$ with $y_1(t_0) = y(t_0) = 0$
    (Eqs. 17-18; the time origin is the record's start, so $c' = \dot x(t_0)$ and
    $c'' = x(t_0)$; the paper's $c''$ for an absolute time axis is $c'' - c' t_0$). Then
    Eq. (19), as corrected,

    $$\ddot x^T(t_j) = [y^T\ y_1^T\ f^T\ (t_j - t_0)\ 1]\,
      [-(M^{-1}K)^T; -(M^{-1}C)^T; D_1^T; d_1^T; d_2^T]$$

    is solved by the SVD least-squares core, with the *measured* accelerations on the
    left and the integrated series as regressors. Eqs. (20)-(21),
    $d_1 = -M^{-1}K c'$ and $d_2 = -M^{-1}K c'' - M^{-1}C c'$, give the initial velocity
    and displacement by a pseudo-inverse of $M^{-1}K$: components along its null space
    (rigid-body modes) do not affect the accelerations at all and are returned as zero;
    `stats["x0_undetermined"]`, `stats["v0_undetermined"]` are the projectors onto the
    undetermined directions (zero matrices when all is determined).

    **Other measured quantities** (`quantity`, inferred from the record when None: `a` if
    present, else `v`, else `x`):

    - `"v"` (velocity): the series is differentiated (accelerations) and integrated
      once ($x = y + c''$); regressors $[y\ \dot x\ f\ 1]$, unknown $d_2 = -M^{-1}K c''$;
      the initial velocity is the series at $t_0$.
    - `"x"` (displacement): the series is differentiated twice; regressors $[x\ \dot x\ f]$
      (no integration constants); both initial conditions are the series at $t_0$.

    **Degree.** `degree=None` picks it from the data: the smallest degree at which the
    expansion residual (relative RMS, per channel) reaches the floor the basis can reach,
    the noise level or round-off for exact data (precisely: the dropped terms hold no
    more energy than white noise at the floor's level, within three standard deviations
    of the chi-square count). One QR of the basis matrix gives the residual at every
    degree up to `max_degree` (default $\lfloor\sqrt{9m}\rfloor - 1$ for m samples, where
    least squares on equispaced samples stays well conditioned); that bound is static and
    the choice is made with masks, so the automatic degree works under `jax.jit` and
    `jax.vmap` too (gradients flow at the chosen degree). The series counts as converged when the residual stops falling with at
    least max(4, N_max/5) spare terms; otherwise (a discontinuous signal such as the
    response to bang-bang forcing) the result is `RESULTS.series_not_converged`.
    `stats` has `expansion_residual` (largest channel), `expansion_residuals`,
    `degree`, `max_degree` and `residual_by_degree` besides the regression diagnostics.
    A signal needs roughly $N \approx \omega_{max}(t_1 - t_0)/2 + 30$ terms for full
    float64 accuracy: choose records with $N^2 \lesssim 9m$.

    **Arguments:**

    - `degree`: a fixed (static) polynomial degree N - 1, or None (automatic).
    - `max_degree`: the largest degree tried (static); default from the number of samples.
    - `quantity`: `"a"`, `"v"` or `"x"`, or None (inferred). The long names
      `"acceleration"`, `"velocity"`, `"displacement"` are deprecated spellings.
    - `tol`: optionally, the largest acceptable expansion residual (e.g. 1e-10 for exact
      data); a larger residual gives `RESULTS.series_not_converged`.
    - `rcond`: rank threshold of the regression (see `StateSpace`).
    - `ic_rcond`: rank threshold of $M^{-1}K$ in Eqs. (20)-(21).
    - `edge`: for `"v"` and `"x"`, the fraction of the span at each end
      whose samples are left out of the regression (default 0.025): the differentiated
      series there is least accurate (Markov's $N^2$ against Bernstein's
      $N/\sqrt{1-\tau^2}$ inside). The series is still fitted to every sample.

    **Returns** (through [`jaxvib.identify`][]): an `Identification` whose `model` is a
    `StateSpaceModel` and `initial_conditions` is `(x0, v0)` at `t[0]`.

    **Example:**

    ```python
    rec = jaxvib.measure(jaxvib.simulate(model, exc, ts, x0=x0), quantities=("a", "f"))
    sol = jaxvib.identify(rec, jaxvib.Chebyshev())
    sol.model.eigenvalues(), sol.initial_conditions, sol.stats["degree"]
    ```
    """

    degree: int | None = eqx.field(static=True, default=None)
    max_degree: int | None = eqx.field(static=True, default=None)
    quantity: str | None = eqx.field(static=True, default=None, converter=_short_quantity)
    tol: float | None = eqx.field(static=True, default=None)
    rcond: float | None = eqx.field(static=True, default=None)
    ic_rcond: float = eqx.field(static=True, default=DEFAULT_IC_RCOND)
    edge: float = eqx.field(static=True, default=0.025)

    cli_name: ClassVar[str] = "chebyshev"
    cli_requires: ClassVar[tuple[str, ...]] = ("a", "f")
    # Not Gram-sufficient: the series fit needs the samples in time order.
    gram_sufficient: ClassVar[bool] = False
    stats_keys: ClassVar[tuple[str, ...]] = _lstsq.STATS_KEYS + (
        "expansion_residual",
        "expansion_residuals",
        "degree",
        "max_degree",
        "residual_by_degree",
        "x0_undetermined",
        "v0_undetermined",
    )

    def truth(self, model):
        ss = StateSpaceModel.from_structural(model)
        return {"MinvK": ss.MinvK, "MinvC": ss.MinvC, "D1": ss.D1}

    def estimates(self, solution):
        m = solution.model
        return {"MinvK": m.MinvK, "MinvC": m.MinvC, "D1": m.D1}

    def min_samples(self, n: int, r: int) -> int:
        # Columns of Eq. (19): y, y1, f and the integration constants (two for
        # accelerations, the default assumption when `quantity` is inferred).
        constants = {"a": 2, "v": 1, "x": 0}[self.quantity or "a"]
        return 2 * n + r + constants

    def __check_init__(self):
        for name in ("degree", "max_degree"):
            val = getattr(self, name)
            if val is not None and (not isinstance(val, int | np.integer) or val < 0):
                raise ValueError(f"`{name}` must be a non-negative int or None, got {val!r}.")
        if self.quantity is not None and self.quantity not in _LONG:
            raise ValueError(
                f"`quantity` must be one of ('a', 'v', 'x') or None, got {self.quantity!r}."
            )
        if not 0 <= self.edge < 0.5:
            raise ValueError(f"`edge` must be in [0, 0.5), got {self.edge!r}.")
        if self.tol is not None and not self.tol > 0:
            raise ValueError(f"`tol` must be positive, got {self.tol!r}.")

    def _record(self, data) -> TimeRecord:
        if not isinstance(data, TimeRecord):
            raise TypeError(
                "Chebyshev identifies from one TimeRecord (its series live on that record's "
                f"time span), got {type(data).__name__}; identify each record separately."
            )
        return data

    def _which(self, rec: TimeRecord) -> str:
        if self.quantity is not None:
            q = _LONG[self.quantity]
            if getattr(rec, _FIELD[q]) is None:
                raise ValueError(
                    f"Chebyshev(quantity={self.quantity!r}) needs `{_FIELD[q]}` in the record; "
                    "it is missing."
                )
            return q
        for q in _QUANTITIES:
            if getattr(rec, _FIELD[q]) is not None:
                return q
        raise AssertionError

    def _terms(self, m: int, q: str) -> tuple[int | None, int]:
        need = {"acceleration": 1, "velocity": 2, "displacement": 3}[q]
        N_max = cheb.default_terms(m) if self.max_degree is None else self.max_degree + 1
        terms = None if self.degree is None else self.degree + 1
        if terms is not None:
            N_max = max(N_max, terms)
            if terms < need:
                raise ValueError(
                    f"`degree` must be at least {need - 1} for quantity {q!r}, got {self.degree}."
                )
        work = float(m) * N_max**2
        if work > MAX_STREAMED_WORK:
            gb = m * N_max * 8 * _BASIS_COPIES / 1e9
            raise ValueError(
                f"Chebyshev: a series of up to {N_max} terms on {m} samples is {work:.3g} "
                f"multiply-adds (m N^2) streamed, more than MAX_STREAMED_WORK = "
                f"{MAX_STREAMED_WORK:g} (a whole basis would need {gb:.3g} GB). A signal "
                "needs about omega_max (t1 - t0) / 2 + 30 terms: give `max_degree` (or "
                "`degree`) near that, downsample the record, or identify shorter segments."
            )
        if N_max > m - 2:
            raise ValueError(
                f"The series needs fewer terms than samples: degree {N_max - 1} with {m} "
                "samples; lower `degree`/`max_degree` or sample faster."
            )
        return terms, N_max

    def _interior(self, w, tau):
        # Derivatives of a least-squares series are least accurate at the ends of the span
        # (Markov's N^2 there against Bernstein's N / sqrt(1 - tau^2) inside): regression
        # rows whose left side is a differentiated series come from the interior only.
        return jnp.where(jnp.abs(tau) <= 1.0 - 2.0 * self.edge, w, 0.0)

    def _series(self, rec: TimeRecord, block: bool):
        q = self._which(rec)
        m = rec.m
        terms, N_max = self._terms(m, q)
        w = jnp.ones(m) if rec.weights is None else rec.weights
        tau, h = cheb.time_map(rec.t)
        meas = getattr(rec, _FIELD[q])
        if block:
            sf = cheb.fit_blocked(tau, meas, w, N_max, terms, self.tol, BLOCK_ROWS)
        else:
            sf = cheb.fit(tau, meas, w, N_max, terms, self.tol)
        return q, sf, tau, h, w, meas

    @staticmethod
    def _series_coefs(q, c, h):
        """The coefficient arrays the regression rows evaluate (static structure per q)."""
        if q == "acceleration":
            c1 = cheb.integrate(c, h)
            return (c1, cheb.integrate(c1, h))
        if q == "velocity":
            return (cheb.differentiate(c, h), c, cheb.integrate(c, h))
        cv = cheb.differentiate(c, h)
        return (c, cv, cheb.differentiate(cv, h))

    def _rows(self, q, coefs, tau, s, f, meas, w):
        """Rows of Eq. (19) at the samples `tau` (physical time from t0 `s`): the regressor
        Z, the left side, its weights and the (y, y1, a) series (whole records or blocks)."""
        m = tau.shape[0]
        f = [] if f is None else [f]
        if q == "acceleration":
            y1 = cheb.evaluate(coefs[0], tau)
            y = cheb.evaluate(coefs[1], tau)
            Z = jnp.concatenate([y, y1, *f, s[:, None], jnp.ones((m, 1))], axis=1)
            return Z, meas, w, (y, y1, meas)
        if q == "velocity":
            a = cheb.evaluate(coefs[0], tau)
            v = cheb.evaluate(coefs[1], tau)
            y = cheb.evaluate(coefs[2], tau)
            Z = jnp.concatenate([y, v, *f, jnp.ones((m, 1))], axis=1)
            return Z, a, self._interior(w, tau), (y, v, a)
        x = cheb.evaluate(coefs[0], tau)
        v = cheb.evaluate(coefs[1], tau)
        a = cheb.evaluate(coefs[2], tau)
        Z = jnp.concatenate([x, v, *f], axis=1)
        return Z, a, self._interior(w, tau), (x, v, a)

    def _initial(self, q, c, h):
        at0 = lambda coef: jnp.sum(coef * ((-1.0) ** jnp.arange(coef.shape[0]))[:, None], axis=0)
        if q == "acceleration":
            return None, None
        if q == "velocity":
            return None, at0(c)
        return at0(c), at0(cheb.differentiate(c, h))

    def _setup(self, rec: TimeRecord) -> _Setup:
        q, sf, tau, h, w, meas = self._series(rec, block=False)
        s = rec.t - rec.t[0]
        Z, U, wr, (y, y1, a) = self._rows(q, self._series_coefs(q, sf.coef, h), tau, s, rec.f, meas, w)
        x0, v0 = self._initial(q, sf.coef, h)
        return _Setup(Z, U, wr, sf, x0, v0, y, y1, a)

    def _blocked(self, rec: TimeRecord) -> bool:
        q = self._which(rec)
        _, N_max = self._terms(rec.m, q)
        return rec.m * N_max * 8 * _BASIS_COPIES / 1e9 > BLOCKED_ABOVE_GB

    def _solve_blocked(self, rec: TimeRecord):
        """Series fit and regression streamed over blocks of `BLOCK_ROWS` samples: neither
        the m x N basis nor the m x (2n + r + 2) regressor is held."""
        q, sf, tau, h, w, meas = self._series(rec, block=True)
        coefs = self._series_coefs(q, sf.coef, h)
        s = rec.t - rec.t[0]
        arrays = (tau, s, meas) + (() if rec.f is None else (rec.f,))

        def make(tb, sb, mb, *rest):
            *fb, wb = rest
            Z, U, wr, _ = self._rows(q, coefs, tb, sb, fb[0] if fb else None, mb, wb)
            return Z, U, wr

        lst = _lstsq.solve_blocked(make, arrays, w, self.rcond, BLOCK_ROWS)
        w_reg = w if q == "acceleration" else self._interior(w, tau)
        x0, v0 = self._initial(q, sf.coef, h)
        return lst, sf, w_reg, x0, v0

    def _labels(self, rec: TimeRecord, q: str) -> list[str]:
        n = rec.n
        names = {
            "acceleration": ("y (displacement series)", "y1 (velocity series)"),
            "velocity": ("y (displacement series)", "velocity"),
            "displacement": ("displacement", "velocity"),
        }[q]
        labels = [f"{names[0]} at DOF {i + 1}" for i in range(n)]
        labels += [f"{names[1]} at DOF {i + 1}" for i in range(n)]
        if rec.f is not None:
            labels += [f"force channel {c + 1}" for c in range(rec.f.shape[1])]
        if q == "acceleration":
            labels += ["t (d1 = -M^-1 K c')"]
        if q in ("acceleration", "velocity"):
            labels += ["1 (d2)"]
        return labels

    def fit(self, data) -> Identification:
        rec = self._record(data)
        q = self._which(rec)
        n = rec.n
        r = 0 if rec.f is None else rec.f.shape[1]
        if self._blocked(rec):
            sol, series, w_reg, sx0, sv0 = self._solve_blocked(rec)
        else:
            st = self._setup(rec)
            sol = _lstsq.solve(st.Z, st.U, st.w, self.rcond)
            series, w_reg, sx0, sv0 = st.series, st.w, st.x0, st.v0
        P = sol.P
        MinvK, MinvC = -P[:n].T, -P[n : 2 * n].T
        D1 = P[2 * n : 2 * n + r].T if r else jnp.zeros((n, 0))
        # Eqs. (20)-(21) by a pseudo-inverse of M^-1 K (singular with rigid-body modes).
        U_, sv, Vt = _linalg.svd(MinvK)
        live = sv > self.ic_rcond * sv[0]
        inv = jnp.where(live, 1.0 / jnp.where(live, sv, 1.0), 0.0)
        pinv = lambda b: Vt.T @ (inv * (U_.T @ b))
        null = Vt.T @ (jnp.where(live, 0.0, 1.0)[:, None] * Vt)
        zero = jnp.zeros((n, n))
        if q == "acceleration":
            d1, d2 = P[2 * n + r], P[2 * n + r + 1]
            v0 = -pinv(d1)
            x0 = -pinv(d2 + MinvC @ v0)
            undet = (null, null)
        elif q == "velocity":
            d2 = P[2 * n + r]
            v0 = sv0
            x0 = -pinv(d2)
            undet = (null, zero)
        else:
            x0, v0 = sx0, sv0
            undet = (zero, zero)
        n_samples = jnp.sum(w_reg > 0)
        forces_ok = (
            None if rec.f is None else lambda: _lstsq.force_rank(rec.f, w_reg, self.rcond) == r
        )
        data_ok = finite(rec.x, rec.v, rec.a, rec.f)
        lst = _lstsq.result_code(sol, n_samples, data_ok, forces_ok)
        fatal = (lst == RESULTS.nonfinite_data) | (lst == RESULTS.not_enough_samples)
        result = RESULTS.where(series.converged | fatal, lst, RESULTS.series_not_converged)
        stats = _lstsq.stats(sol, n_samples)
        stats.update(
            expansion_residual=jnp.max(series.residual),
            expansion_residuals=series.residual,
            degree=series.terms - 1,
            max_degree=jnp.asarray(series.coef.shape[0] - 1),
            residual_by_degree=series.residual_by_terms,
            x0_undetermined=undet[0],
            v0_undetermined=undet[1],
        )
        model = StateSpaceModel(MinvK=MinvK, MinvC=MinvC, D1=D1)
        return Identification(model=model, result=result, stats=stats, initial_conditions=(x0, v0))

    def explain(self, data, solution) -> str:
        rec = self._record(data)
        q = self._which(rec)
        code = failure(solution.result)
        if code == RESULTS.series_not_converged:
            st = solution.stats
            res = float(np.max(np.asarray(st["expansion_residual"])))
            deg = int(np.max(np.asarray(st["degree"])))
            top = int(np.max(np.asarray(st["max_degree"])))
            by = np.asarray(st["residual_by_degree"]).reshape(-1, top + 1)[0]
            return (
                f"Chebyshev: {RESULTS[code]} The {q} series leaves a "
                f"relative RMS residual of {res:.3g} at degree {deg} (max_degree {top}; "
                f"{by[top // 2]:.3g} at degree {top // 2}, {by[top]:.3g} at degree {top}): "
                "it is still falling, so the signal is not resolved, which happens with "
                "discontinuous forcing (BangBang). Use a smooth excitation (SweptSine, "
                "Harmonic, Multisine), sample faster (more samples allow a higher degree) or "
                "shorten the record."
            )
        st = self._setup(rec)
        rows = Rows(x=st.y, v=st.y1, a=st.a, f=rec.f, B=rec.B, w=st.w)
        Zw = np.asarray(st.Z) * np.sqrt(np.asarray(st.w))[:, None]
        return explain_regression(solution, rows, Zw, self._labels(rec, q), "Chebyshev")
