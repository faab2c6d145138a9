r"""Output-error (maximum-likelihood) identification from noisy measured responses."""

from collections.abc import Sequence
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.flatten_util as jfu
import jax.numpy as jnp
import jax.scipy.special as jsp
import lineax as lx
import numpy as np
import optimistix as optx

from .. import _linalg
from .._checks import concrete
from .._excitation import AbstractExcitation
from .._model import StateSpaceModel, StructuralModel
from .._parametrised._rank import describe_null_space
from .._record import TimeRecord
from .._simulate import AbstractSimulator, Diffrax, ZeroOrderHold
from .._solution import RESULTS, Identification
from .._uncertainty import build, scaled_inverse, state_names
from ._output_model import (
    QUANTITIES,
    check_parametrised_initial,
    discretise,
    is_parametrised,
    make_sensors,
    make_structure,
    predict,
    predict_continuous,
)
from .base import AbstractIdentifier


class _LeastSquaresQR(lx.AbstractLinearSolver):
    """Least squares by Householder QR of [J | b] (R and Q^T b in one factorisation), one
    LAPACK call per matrix under vmap (jaxvib._linalg), for optimistix's Gauss-Newton and
    Levenberg-Marquardt steps. Not transposable (the fit is not differentiated through)."""

    def init(self, operator, options):
        del options
        zeros = jax.tree_util.tree_map(
            lambda s: jnp.zeros(s.shape, s.dtype), operator.in_structure()
        )
        return operator.as_matrix(), zeros

    def compute(self, state, vector, options):
        del options
        J, zeros = state
        b, _ = jfu.ravel_pytree(vector)
        P = J.shape[1]
        R = _linalg.qr_r(jnp.concatenate([J, b[:, None]], axis=1))
        x = _linalg.solve(R[:P, :P], R[:P, P])
        _, unravel = jfu.ravel_pytree(zeros)
        return unravel(x), lx.RESULTS.successful, {}

    def transpose(self, state, options):
        # Never reached: optimistix differentiates Gauss-Newton's fixed point by the
        # implicit function theorem, not through the steps' linear solves (the contract
        # test checks grad through OutputError against finite differences).
        raise NotImplementedError(
            "OutputError's Gauss-Newton step solver has no transpose; differentiate the "
            "fitted estimate (optimistix's implicit adjoint), not the step."
        )

    def conj(self, state, options):
        return state, options  # real Jacobians: the conjugate solve is the same solve

    def assume_full_rank(self):
        return True


class _NormalEquations(lx.AbstractLinearSolver):
    """Least squares by column-scaled normal equations with one step of iterative
    refinement (corrected semi-normal equations), one LAPACK call per matrix under vmap.

    About 25x cheaper than Householder QR for the tall Jacobians of output error (38400 x
    152 in the 8-DOF benchmark: 0.07 s against 1.9 s of CPU). The step is then accurate
    to about cond(J)^2 * eps relative rather than cond(J) * eps, which only changes how
    fast Gauss-Newton converges, not where: the fixed point is where the exactly
    evaluated gradient J^T r vanishes. `_LeastSquaresQR` is the robust alternative."""

    def init(self, operator, options):
        del options
        zeros = jax.tree_util.tree_map(
            lambda s: jnp.zeros(s.shape, s.dtype), operator.in_structure()
        )
        J = operator.as_matrix()
        d = jnp.sqrt(jnp.sum(J**2, axis=0))
        d = jnp.where(d > 0, d, 1.0)
        Js = J / d[None, :]
        return Js, d, Js.T @ Js, zeros

    def compute(self, state, vector, options):
        del options
        Js, d, N, zeros = state
        b, _ = jfu.ravel_pytree(vector)
        x = _linalg.solve(N, Js.T @ b)
        x = x + _linalg.solve(N, Js.T @ (b - Js @ x))
        _, unravel = jfu.ravel_pytree(zeros)
        return unravel(x / d), lx.RESULTS.successful, {}

    def transpose(self, state, options):
        # Never reached: optimistix differentiates Gauss-Newton's fixed point by the
        # implicit function theorem, not through the steps' linear solves (the contract
        # test checks grad through OutputError against finite differences).
        raise NotImplementedError(
            "OutputError's Gauss-Newton step solver has no transpose; differentiate the "
            "fitted estimate (optimistix's implicit adjoint), not the step."
        )

    def conj(self, state, options):
        return state, options  # real Jacobians: the conjugate solve is the same solve

    def assume_full_rank(self):
        return True


def _default_solver():
    # Steps below 1e-10 of the (scaled, O(1)) unknowns: the setting every exact-data test
    # was run with (a CLI test failed once under 1e-8; cause not isolated).
    return optx.GaussNewton(rtol=1e-10, atol=1e-10, linear_solver=_NormalEquations())


def levenberg_marquardt(rtol: float = 1e-10, atol: float = 1e-10):
    """optimistix's Levenberg-Marquardt with the vmap-safe least-squares solve, for
    `OutputError(solver=...)` from poor starts."""
    return optx.LevenbergMarquardt(rtol=rtol, atol=atol, linear_solver=_LeastSquaresQR())


# A record's `f` agrees with the excitation's samples to this fraction of their peak.
_AGREE_TOL = 1e-8


def _as_records(data) -> list[TimeRecord]:
    if isinstance(data, TimeRecord):
        return [data]
    if isinstance(data, Sequence) and not isinstance(data, str) and len(data) > 0:
        if all(isinstance(d, TimeRecord) for d in data):
            return list(data)
    raise TypeError(
        "OutputError needs a TimeRecord or a non-empty sequence of TimeRecords (several "
        f"tests of one structure); got {type(data).__name__}."
    )


class _Data(eqx.Module):
    """The records as OutputError sees them: measured channels, masks, held forces (the
    excitation's samples when one is given), and with a continuous excitation the sample
    times and the excitations."""

    Y: list  # (m_k, p) measured channels, zero where missing
    mask: list  # (m_k, p) bool, True where a sample is used
    u: list  # (m_k, r) held forces
    dt: list
    finite: jax.Array  # no inf in the used data or the forces
    t: list | None = None  # (m_k,) sample times (continuous excitation only)
    exc: tuple | None = None  # one excitation per record (continuous excitation only)
    agrees: Any = True  # records' `f` agree with the excitation's samples


class OutputError(AbstractIdentifier):
    r"""Maximum-likelihood (output-error) identification under Gaussian output noise.

    Minimises $\sum_{k,j,c} \sigma_c^{-2}\,(y_{kjc} - \hat y_{kjc}(p))^2$ over the model
    parameters and the unknown initial state of each record k, where $\hat y$ is the
    model's response to the *measured* forces by the exact zero-order-hold recursion
    (the force held over each sample interval; see `ZeroOrderHold`), or, when the force
    is a continuous excitation (`excitation=`: a swept sine, a multisine, a force
    interpolated between its samples), by `diffrax.diffeqsolve` of the model's
    first-order ODE driven by it; $y$ is the measured x, v and/or a channels. Unlike
    equation-error least squares (ConfigurationSpace, StateSpace), noise on the responses
    does not bias the estimate: it is consistent and asymptotically efficient (at the Cramér-Rao bound, [`jaxvib.cramer_rao`][]).

    The sensitivities come from JAX-differentiated system matrices propagated by their
    own exact recursion (forward mode, never finite differences), accumulated straight into
    per-channel normal equations (with `excitation=`: forward mode through the diffrax
    solve, `diffrax.ForwardMode`); the default iteration is Gauss-Newton, safeguarded by a
    line search and Levenberg-Marquardt damping on the same normal equations (the cost
    never increases), stopped when the step is below ~0.3 of the estimate's standard errors
    (Fisher metric); any optimistix least-squares solver can be given instead. Channel weights $1/\sigma_c$: the given `noise`
    standard deviations, or (default) a first pass weighted by each channel's RMS, then a
    second pass weighted by each channel's residual RMS (the ML estimate of the noise).
    Samples that are NaN (missing; see `TimeRecord(missing="allow")`) or have zero weight
    are skipped.

    **Arguments:**

    - `structure`: `"state-space"` (default: $M^{-1}K$, $M^{-1}C$, $D_1 = M^{-1}B$ all
      free, needs sensors at every DOF), `"structural"` (symmetric C, K with `known_mass`
      and the record's B), or a parametrised model (an object with `.model(theta) ->
      StructuralModel`, nominal `.theta` and optionally `.names`): physical parameters,
      which make fewer sensors than DOFs identifiable. Only its `free` parameters are
      unknowns (the fixed ones stay at their nominal values; `uncertainty.names`/`theta`
      list the free ones); those it marks `positive` are stepped in log coordinates, so
      they stay positive; parameters the data do not determine come back NaN, named by
      `explain` (result `rank_deficient`).
    - `known_mass`: the n x n mass matrix for `structure="structural"`.
    - `dofs`: the model DOFs (0-based) of the record's response channels (default:
      channel i is DOF i). Fewer channels than DOFs need a parametrised structure.
    - `initial`: the start: a model (`StructuralModel`, `StateSpaceModel`; for a
      parametrised structure a parametrised model or a vector of all or of the free
      parameters), or an identifier whose estimate on the
      same data is the start (e.g. `StateSpace()`). Default: `StateSpace()` /
      `ConfigurationSpace(known_mass=...)` least squares when x, v, a are all measured,
      the nominal `theta` of a parametrised structure, else a subspace start.
    - `initial_state`: `"estimate"` (default; x0, v0 of each record are unknowns) or
      `"zero"` (records start at rest).
    - `noise`: per-channel noise standard deviations (p,) in the channel order x, v, a
      each at every record channel; default estimated from the residuals.
    - `solver`: default (None) the safeguarded Gauss-Newton above; or an optimistix
      least-squares solver, e.g. `jaxvib.levenberg_marquardt()`.
    - `max_steps`: per pass (default 100).
    - `excitation`: the force as a continuous excitation (any jaxvib excitation, e.g.
      `SweptSine`, `Multisine`, `Sampled(t, f, interpolation="linear")`), or a tuple of
      one per record. The records may then have `f=None`; a record's `f`, when given,
      must equal the excitation's samples at its times (the held midpoint values with
      `simulator=ZeroOrderHold()`). Default None: the records' sampled `f`, held over
      each interval (exact for zero-order-hold forces; for a continuous force that is an
      O(dt) model error, which biases the estimate even on exact data).
    - `simulator`: with `excitation`, how the model response is computed: `Diffrax()`
      (default; its solver, `rtol`, `atol` and `max_steps`, stepping onto the sample
      times and the excitation's jumps, as `simulate`) or `ZeroOrderHold()` (the
      excitation held at each interval's midpoint, as `simulate(...,
      simulator=ZeroOrderHold())` and `cramer_rao` by default). The default start
      (least squares or `Subspace`) uses the excitation's samples as the forces. With
      `Diffrax()` the fit is differentiable in the data by forward mode (`jax.jvp`,
      `jax.jacfwd`, through the implicit function theorem as for sampled forces), not by
      `jax.grad`: diffrax's forward-mode solves are while loops, which JAX cannot
      transpose.

    **Returns** (through [`jaxvib.identify`][]): an `Identification` with the model, the
    `initial_conditions` `(x0, v0)` (stacked over records when several), `uncertainty` (a
    [`jaxvib.Uncertainty`][]: the inverse Fisher information at the estimate with the
    estimated noise, standard errors of the matrices, eigenvalues, frequencies, damping
    ratios) and `stats`: `iterations`, `cost`, `residual_rms` and `noise_std` per
    channel, `whiteness` (Ljung-Box p-value per channel of the first record's residuals at
    20 lags; small values mean the model misses dynamics), `condition_number` (of the
    scaled Fisher information), `rank`, `unknowns`, `n_samples`, `jacobians` (sensitivity
    evaluations), `start_rank` (rank at the start). A fit that does not converge, or ends
    at a degenerate model (rank lost on the way), is `RESULTS.fit_not_converged`;
    `RESULTS.rank_deficient` is kept for data that do not determine the model.

    **Example:**

    ```python
    sol = jaxvib.identify(record, jaxvib.OutputError())
    sol.model.eigenvalues(), sol.uncertainty.frequency_std
    # The force a continuous swept sine (the record's f, if any, its samples):
    sweep = jaxvib.SweptSine(1.0, 1.0, 12.0, 15.0)
    sol = jaxvib.identify(record, jaxvib.OutputError(excitation=sweep))
    ```
    """

    cli_name: ClassVar[str] = "output-error"
    cli_requires: ClassVar[tuple[str, ...]] = ("f",)
    gram_sufficient: ClassVar[bool] = False
    stats_keys: ClassVar[tuple[str, ...]] = (
        "iterations",
        "cost",
        "residual_rms",
        "noise_std",
        "whiteness",
        "condition_number",
        "rank",
        "unknowns",
        "n_samples",
    )

    structure: Any = "state-space"
    known_mass: Any = None
    dofs: tuple[int, ...] | None = eqx.field(static=True, default=None)
    initial: Any = None
    initial_state: str = eqx.field(static=True, default="estimate")
    noise: Any = None
    solver: Any = None
    max_steps: int = eqx.field(static=True, default=100)
    excitation: Any = None
    simulator: Any = None

    def __check_init__(self):
        exc = self.excitation
        excs = tuple(exc) if isinstance(exc, list | tuple) else (exc,)
        if exc is not None and (
            not excs or not all(isinstance(e, AbstractExcitation) for e in excs)
        ):
            bad = next((e for e in excs if not isinstance(e, AbstractExcitation)), exc)
            raise TypeError(
                "`excitation` must be a jaxvib excitation (SweptSine, Multisine, "
                "Sampled(t, f, interpolation='linear'), ...) or a tuple of one per record, "
                f"got {type(bad).__name__}."
            )
        if self.simulator is not None:
            if not isinstance(self.simulator, Diffrax | ZeroOrderHold):
                raise TypeError(
                    "`simulator` must be jaxvib.Diffrax(...) or jaxvib.ZeroOrderHold(), got "
                    f"{type(self.simulator).__name__}."
                )
            if exc is None:
                raise ValueError(
                    "`simulator=` applies to a continuous `excitation=`; without one the "
                    "records' sampled `f` is held over each interval (exact zero-order "
                    "hold). For a force measured and interpolated between its samples pass "
                    "`excitation=jaxvib.Sampled(record.t, record.f, interpolation='linear')`."
                )
        if self.initial_state not in ("estimate", "zero"):
            raise ValueError(
                f"`initial_state` must be 'estimate' or 'zero', got {self.initial_state!r}."
            )
        if not (is_parametrised(self.structure) or self.structure in ("state-space", "structural")):
            raise ValueError(
                "`structure` must be 'state-space', 'structural' or a parametrised model "
                f"(with `.model(theta)` and `.theta`), got {self.structure!r}."
            )
        check_parametrised_initial(self.structure, self.initial)

    # --- the identifier contract ------------------------------------------------------
    def truth(self, model: StructuralModel) -> dict[str, jax.Array]:
        if is_parametrised(self.structure):
            return {"M": model.M, "C": model.C, "K": model.K}
        if self.structure == "structural":
            return {"C": model.C, "K": model.K}
        ref = StateSpaceModel.from_structural(model)
        return {"MinvK": ref.MinvK, "MinvC": ref.MinvC, "D1": ref.D1}

    def estimates(self, solution: Identification) -> dict[str, jax.Array]:
        mdl = solution.model
        if is_parametrised(self.structure) or self.structure == "structural":
            keys = ("M", "C", "K") if is_parametrised(self.structure) else ("C", "K")
            return {k: getattr(mdl, k) for k in keys}
        return {"MinvK": mdl.MinvK, "MinvC": mdl.MinvC, "D1": mdl.D1}

    def min_samples(self, n: int, r: int) -> int:
        # Accelerations at every DOF: n equations per sample for 2n^2 + nr + 2n unknowns.
        return 2 * n + r + 2

    # --- set-up -----------------------------------------------------------------------
    @property
    def _continuous(self) -> bool:
        """The model response by diffrax (a continuous excitation with `Diffrax()`)."""
        return self.excitation is not None and not isinstance(self.simulator, ZeroOrderHold)

    def _sim(self) -> AbstractSimulator:
        return Diffrax() if self.simulator is None else self.simulator

    def _excitations(self, records) -> tuple | None:
        """One excitation per record (None without `excitation=`), shape-checked."""
        if self.excitation is None:
            return None
        exc = self.excitation
        K = len(records)
        if isinstance(exc, AbstractExcitation):
            if K != 1:
                raise ValueError(
                    f"`excitation` is one excitation but the data hold {K} records: pass a "
                    f"tuple of {K} excitations, one per record (the same one repeated if the "
                    "tests share it)."
                )
            excs = (exc,)
        else:
            excs = tuple(exc)
            if len(excs) != K:
                raise ValueError(
                    f"`excitation` holds {len(excs)} excitations but the data hold {K} "
                    "records: give one per record."
                )
        for k, (e, rec) in enumerate(zip(excs, records, strict=True)):
            where = f" (record {k})" if K > 1 else ""
            if rec.f is not None and rec.f.shape[1] != e.r:
                raise ValueError(
                    f"`excitation`{where} has {e.r} channels but the record's `f` has "
                    f"{rec.f.shape[1]}; they must describe the same force channels."
                )
        if len({e.r for e in excs}) != 1:
            raise ValueError(
                f"The excitations have {sorted({e.r for e in excs})} channels; all records "
                "must have the same force channels."
            )
        return excs

    def _excitation_samples(self, exc, t):
        """The forces (m, r) the model sees at the samples: f(t_j) (diffrax), or the value
        at each interval's midpoint, held over it (zero-order hold, as `simulate`)."""
        if self._continuous:
            return exc.sample(t)
        return exc.sample(t + (t[1] - t[0]) / 2)

    def check_data(self, data) -> None:
        """On concrete data (before the jitted fit): a record's `f` must agree with the
        excitation's samples."""
        if self.excitation is None or not concrete(self.excitation):
            return
        records = _as_records(data)
        excs = self._excitations(records)
        for k, (e, rec) in enumerate(zip(excs, records, strict=True)):
            if rec.f is None:
                continue
            want = np.asarray(self._excitation_samples(e, rec.t))
            got = np.asarray(rec.f)
            err = np.max(np.abs(got - want))
            peak = np.max(np.abs(want))
            if not err <= _AGREE_TOL * peak:
                where = f"record {k}'s" if len(records) > 1 else "the record's"
                at = (
                    "at its sample times"
                    if self._continuous
                    else "at the midpoints of its intervals (simulator=ZeroOrderHold())"
                )
                raise ValueError(
                    f"`excitation` does not match {where} `f`: the excitation sampled {at} "
                    f"differs from `f` by up to {err:.3g} (peak {peak:.3g}). Pass the "
                    "excitation that made the record, or the record with `f=None`"
                    + (
                        ""
                        if not self._continuous
                        else "; a record from simulate(..., simulator=ZeroOrderHold()) holds the "
                        "midpoint values, so use simulator=ZeroOrderHold() for it"
                    )
                    + "."
                )

    def _setup(self, records):
        qs = [tuple(q for q in QUANTITIES if getattr(rec, q) is not None) for rec in records]
        if len(set(qs)) != 1:
            raise ValueError(
                f"All records must measure the same quantities (x, v, a); got {sorted(set(qs))}."
            )
        quantities = qs[0]
        channels = {rec.n for rec in records}
        if len(channels) != 1:
            raise ValueError(f"All records must have the same response channels, got {channels}.")
        nch = channels.pop()
        excs = self._excitations(records)
        rs = {0 if rec.f is None else rec.f.shape[1] for rec in records}
        if excs is not None:
            rs = {excs[0].r}
        if len(rs) != 1:
            raise ValueError(f"All records must have the same force channels, got {sorted(rs)}.")
        r = rs.pop()
        if is_parametrised(self.structure):
            n = self.structure.model(jnp.asarray(self.structure.theta, dtype=jnp.float64)).n
        elif self.structure == "structural":
            if self.known_mass is None:
                raise ValueError(
                    "OutputError(structure='structural') needs `known_mass=` (n x n): "
                    "without it M, C, K are fixed only up to a common scale."
                )
            n = int(np.shape(self.known_mass)[0])
        else:
            n = nch
        dofs = tuple(range(nch)) if self.dofs is None else self.dofs
        if len(dofs) != nch:
            raise ValueError(
                f"`dofs` names {len(dofs)} model DOFs but the record has {nch} response channels."
            )
        sensors = make_sensors(quantities, dofs, n)
        if not is_parametrised(self.structure) and len(set(dofs)) != n:
            raise ValueError(
                f"structure={self.structure!r} needs sensors at all {n} DOFs (the record has "
                f"{nch}); with fewer sensors use a parametrised structure (physical "
                "parameters), which can make the problem identifiable."
            )
        B = None
        if self.structure == "structural":
            rec = records[0]
            if rec.B is None:
                raise ValueError("structure='structural' needs the record's force distribution B.")
            B = jnp.zeros((n, r)).at[np.asarray(dofs)].set(rec.B)
        S = make_structure(self.structure, n=n, r=r, known_mass=self.known_mass, B=B)
        if S.r != r:
            if excs is not None:
                raise ValueError(
                    f"`excitation` has {r} channels but the model has r = {S.r} force "
                    "channels (columns of B); match them."
                )
            raise ValueError(f"The structure has {S.r} force channels but the records have {r}.")
        return S, sensors, quantities

    def _data(self, records, quantities, r) -> _Data:
        Y, mask, u, dt = [], [], [], []
        finite = jnp.array(True)
        agrees = jnp.array(True)
        excs = self._excitations(records)
        for k, rec in enumerate(records):
            y = jnp.concatenate([getattr(rec, q) for q in quantities], axis=1)
            ok = ~jnp.isnan(y)
            if rec.weights is not None:
                ok = ok & (rec.weights[:, None] > 0)
            finite = finite & jnp.all(jnp.where(ok, jnp.isfinite(y), True))
            if excs is not None:
                f = self._excitation_samples(excs[k], rec.t)
                if rec.f is not None:  # traced counterpart of `check_data`
                    err = jnp.max(jnp.abs(rec.f - f))
                    agrees = agrees & (err <= _AGREE_TOL * jnp.max(jnp.abs(f)))
            else:
                f = jnp.zeros((rec.m, r)) if rec.f is None else rec.f
            finite = finite & jnp.all(jnp.isfinite(f))
            Y.append(jnp.where(ok, y, 0.0))
            mask.append(ok)
            u.append(jnp.where(jnp.isfinite(f), f, 0.0))
            dt.append(rec.t[1] - rec.t[0])
        if self._continuous:
            return _Data(Y, mask, u, dt, finite, [rec.t for rec in records], excs, agrees)
        return _Data(Y, mask, u, dt, finite, agrees=agrees)

    def _start_data(self, data, records, d):
        """The data the start's identifier sees: with an excitation, the records with the
        excitation's samples as their forces."""
        if self.excitation is None:
            return data
        out = []
        for rec, f in zip(records, d.u, strict=True):
            B = rec.B
            if B is None and f.shape[1] == rec.n:
                B = jnp.eye(rec.n)
            out.append(
                TimeRecord(
                    t=rec.t,
                    x=rec.x,
                    v=rec.v,
                    a=rec.a,
                    f=f,
                    B=B,
                    weights=rec.weights,
                    missing=rec.missing,
                )
            )
        return out[0] if isinstance(data, TimeRecord) else out

    def _start(self, data, records, S, quantities):
        init = self.initial
        if init is None:
            if S.kind == "parametrised":
                return S.pack(S.pmodel)
            if set(quantities) == set(QUANTITIES) and (
                records[0].f is not None or self.excitation is not None
            ):
                from .configuration_space import ConfigurationSpace
                from .state_space import StateSpace

                if S.kind == "structural":
                    ls = ConfigurationSpace(known_mass=S.known_mass, symmetric=True)
                else:
                    ls = StateSpace()
                return S.pack(ls.fit(data).model)
            # Accelerations (or any other incomplete set) and forces: the input-output
            # subspace realisation in physical form is consistent under output noise.
            from .subspace import Subspace

            init = Subspace(physical=True)
        if isinstance(init, AbstractIdentifier):
            return S.pack(init.fit(data).model)
        return S.pack(init)

    # --- the fit ----------------------------------------------------------------------
    def fit(self, data) -> Identification:
        records = _as_records(data)
        for rec in records:
            if rec.m < 2:
                raise ValueError("Each record needs at least two samples.")
        S, sensors, quantities = self._setup(records)
        d = self._data(records, quantities, S.r)
        theta0 = self._start(self._start_data(data, records, d), records, S, quantities)
        n, P, K = S.n, S.size, len(records)
        est_g0 = self.initial_state == "estimate"
        Q = P + (2 * n * K if est_g0 else 0)
        count = sum(jnp.sum(mk, axis=0) for mk in d.mask)  # used samples per channel
        n_used = jnp.maximum(count, 1)
        sig_signal = jnp.sqrt(sum(jnp.sum(yk**2, axis=0) for yk in d.Y) / n_used)
        sig_signal = jnp.where(sig_signal > 0, sig_signal, 1.0)

        # Scale the unknowns to O(1) (the convergence test is on their steps).
        scale_t = _block_scale(S, theta0)
        g_scale = _state_scale(S, sensors, theta0, d)
        scale = jnp.concatenate([scale_t] + ([jnp.tile(g_scale, K)] if est_g0 else []))

        sim = self._sim() if self._continuous else None
        prob = _Problem(S, sensors, d, scale, est_g0, self.max_steps, sim)
        to_params = prob.to_params  # solver coordinates -> parameters (positivity: Structure)

        def residuals(params, sig):
            # Records stacked, each (m_k, p) row-major: as the errors, weighted.
            return (prob.errors_params(params) / sig[None, :]).ravel()

        def scaled(z, sig):
            return residuals(to_params(z), sig)

        def channel_rms(params, E=None):
            E = prob.errors_params(params) if E is None else E  # all records stacked
            return jnp.sqrt(jnp.sum(E**2, axis=0) / n_used)

        z0 = jnp.concatenate([S.to_unknowns(theta0), jnp.zeros(Q - P)]) / scale
        if self.solver is None:
            zfinal, sig, steps, result, lin_final, jacobians, n_start, E_final = (
                self._default_passes(prob, d, z0, sig_signal, n_used)
            )
        else:
            zfinal, sig, steps, result = self._optimistix_passes(
                scaled, z0, sig_signal, channel_rms, to_params
            )
            jacobians = steps + 1  # optimistix: one per step, + the Fisher information
            lin_final = prob.linearise(jax.lax.stop_gradient(zfinal))
            lin_start = jax.lax.stop_gradient(prob.linearise(jax.lax.stop_gradient(z0)))
            n_start = jnp.einsum("c,cqs->qs", 1 / sig_signal**2, lin_start[2])
            E_final = prob.errors_params(to_params(zfinal))
        params = to_params(zfinal)
        theta = params[:P]
        # E_final: the errors at the estimate, one simulation, for the statistics below
        rms = channel_rms(params, E_final)
        total = jnp.sum(count)
        # Noise std: residual RMS with the degrees of freedom of the fit removed.
        # Floored at 1e-13 of the signal: exact (or dead) channels would divide by zero.
        noise_std = (
            sig
            if self.noise is not None
            else jnp.maximum(
                rms * jnp.sqrt(total / jnp.maximum(total - Q, 1.0)), 1e-13 * sig_signal
            )
        )
        # The uncertainty is not differentiated (grad flows through the estimate only):
        # its delta-method Jacobians would need second derivatives of eigenvectors.
        lin_final = jax.lax.stop_gradient(lin_final)
        ns = jax.lax.stop_gradient(noise_std)
        # lin_final is in the solver's coordinates z; the map z -> params is elementwise
        # (scaling, log coordinates of positive parameters), so its Jacobian is diagonal.
        dparams = jax.jvp(prob.to_params, (zfinal,), (jnp.ones_like(zfinal),))[1]
        dparams = jax.lax.stop_gradient(dparams)
        fisher = (
            jnp.einsum("c,cqs->qs", 1 / ns**2, lin_final[2]) / dparams[:, None] / dparams[None, :]
        )
        _, Fs = scaled_inverse(fisher)
        w = _linalg.eigh(Fs)[0]
        cond = w[-1] / jnp.maximum(w[0], jnp.finfo(w.dtype).tiny)
        rank = jnp.sum(w > 1e-14 * w[-1])
        # Rank at the start (column-scaled: the coordinates' diagonal Jacobian drops out).
        _, start_rank = _rank(jax.lax.stop_gradient(n_start))
        # Rank is judged at a converged estimate only: after a failed fit the sensitivities
        # at wherever the iteration stopped say nothing about the data. A rank lost on the
        # way (full at the start, deficient at the end) is the fit's fault too: it ended
        # at a degenerate model (a local minimum), not at a limit of the data.
        converged = result == RESULTS.successful
        result = RESULTS.where(
            converged & (rank < Q) & (start_rank == Q), RESULTS.fit_not_converged, result
        )
        result = RESULTS.where(
            converged & (rank < Q) & (start_rank < Q), RESULTS.rank_deficient, result
        )
        result = RESULTS.where(total < Q, RESULTS.not_enough_samples, result)
        result = RESULTS.where(
            d.finite & jnp.all(jnp.isfinite(params)), result, RESULTS.nonfinite_data
        )
        # A record's `f` that is not the excitation's samples (`check_data` raises on it).
        result = RESULTS.where(d.agrees, result, RESULTS.invalid_data)
        names = S.names + (state_names(n, K) if est_g0 else ())
        unc = build(
            S, jax.lax.stop_gradient(theta), fisher, names, jax.lax.stop_gradient(noise_std)
        )
        theta, unc = S.mark_undetermined(theta, Fs, unc)  # parametrised: NaN, named by explain
        r0 = E_final[: d.Y[0].shape[0]] / noise_std[None, :]
        stats = {
            "iterations": steps,
            "cost": 0.5 * jnp.sum((E_final / noise_std[None, :]) ** 2),
            "residual_rms": rms,
            "noise_std": noise_std,
            "whiteness": _ljung_box(r0, d.mask[0], lags=20),
            "condition_number": cond,
            "rank": rank,
            "unknowns": jnp.asarray(Q),
            "n_samples": total,
            "jacobians": jacobians,
            "start_rank": start_rank,
        }
        if est_g0:
            G = params[P:].reshape(K, 2 * n)
            x0, v0 = G[:, :n], G[:, n:]
            ic = (x0[0], v0[0]) if K == 1 else (x0, v0)
        else:
            ic = None
        return Identification(
            model=S.model(theta),
            result=result,
            stats=stats,
            initial_conditions=ic,
            uncertainty=unc,
        )

    def _default_passes(self, prob, d, z0, sig_signal, n_used):
        """Gauss-Newton (Levenberg-Marquardt damped when a step fails to lower the cost)
        on per-channel normal equations: one Jacobian per accepted step, none for the
        re-weighting or the final Fisher information (the last linearisation is reused)."""
        # The start's linearisation is the first pass's first iteration (one traced
        # `linearise`); its Gram matrix at the signal-RMS weights gives the start's rank.
        lin0 = jax.tree_util.tree_map(
            lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(prob.linearise, z0)
        )
        Q = z0.shape[0]
        w_start = 1 / sig_signal**2
        n0 = jnp.zeros((Q, Q), z0.dtype)
        y2 = sum(jnp.sum(yk**2, axis=0) for yk in d.Y)
        if self.noise is not None:
            sig = jnp.broadcast_to(jnp.asarray(self.noise, dtype=jnp.float64), sig_signal.shape)
            w = 1 / sig**2
            z, (_, lin, steps, nlin, ok, n_start) = _solve_pass(
                prob, z0, lin0, jnp.array(False), w, 0.5 * jnp.dot(w, y2), w_start, n0
            )
            E = prob.errors(z)
        else:
            # The two passes (signal-RMS weights, then residual-RMS weights) are one traced
            # `_solve_pass` in a scan over the passes, the weights its data: half the
            # compile of two traced passes, the same arithmetic. The residual-weighted pass
            # starts from the first pass's last linearisation: its first step is a
            # re-weighted step (no new Jacobian), and where the weights are unchanged it
            # stops at once.
            def one_pass(carry, _):
                z, lin, started, sig, steps, nlin, ok, _root, n_start = carry
                w = 1 / sig**2
                root, (z, lin, s, nl, okp, n_start) = _solve_pass(
                    prob, z, lin, started, w, 0.5 * jnp.dot(w, y2), w_start, n_start
                )
                # The next pass's weights (after the last pass: unused), and the errors at
                # the estimate (the last pass's: the fit's statistics; one traced simulation).
                E = prob.errors(root)
                rms = jnp.sqrt(jnp.sum(E**2, axis=0) / n_used)
                new, need = _reweight(rms, sig_signal)
                new = jnp.where(need, new, sig_signal)
                carry = (
                    z,
                    lin,
                    jnp.array(True),
                    new,
                    steps + s,
                    nlin + nl,
                    ok & okp,
                    root,
                    n_start,
                )
                return carry, (sig, E)

            zero = jnp.zeros((), jnp.int32)
            init = (z0, lin0, jnp.array(False), sig_signal, zero, zero, jnp.array(True), z0, n0)
            (_, lin, _, _, steps, nlin, ok, z, n_start), (sigs, Es) = jax.lax.scan(
                one_pass, init, length=2
            )
            sig, E = sigs[1], Es[1]
        result = RESULTS.where(ok, RESULTS.successful, RESULTS.fit_not_converged)
        # + the start's linearisation in the count
        return z, sig, steps, result, lin, 1 + nlin, n_start, E

    def _optimistix_passes(self, scaled, z0, sig_signal, channel_rms, to_params):
        """The two passes with a user-given optimistix solver (e.g. Levenberg-Marquardt)."""

        def run(z, sig):
            return optx.least_squares(
                scaled, self.solver, z, args=sig, max_steps=self.max_steps, throw=False
            )

        if self.noise is not None:
            sig = jnp.broadcast_to(jnp.asarray(self.noise, dtype=jnp.float64), sig_signal.shape)
            sol = run(z0, sig)
            return sol.value, sig, sol.stats["num_steps"], RESULTS.promote(sol.result)
        sol1 = run(z0, sig_signal)
        sig, need = _reweight(channel_rms(to_params(sol1.value)), sig_signal)
        first = RESULTS.promote(sol1.result)

        def second():
            s2 = run(sol1.value, sig)
            return s2.value, RESULTS.promote(s2.result), s2.stats["num_steps"]

        def skip():
            return sol1.value, first, jnp.zeros_like(sol1.stats["num_steps"])

        value, res2, steps2 = jax.lax.cond(need, second, skip)
        sig = jnp.where(need, sig, sig_signal)
        steps = sol1.stats["num_steps"] + steps2
        result = RESULTS.where(first == RESULTS.successful, res2, first)
        return value, sig, steps, result

    def explain(self, data, solution) -> str:
        st = {k: np.asarray(v) for k, v in solution.stats.items()}
        code = int(np.max(np.asarray(solution.result._value)))
        lines = [f"OutputError: {RESULTS._index_to_message[code]}"]
        unc = solution.uncertainty
        F = None if unc is None else np.asarray(unc.fisher)
        if (
            F is not None
            and code == RESULTS.rank_deficient._value
            and np.all(np.isfinite(F))
            and "rank" in st
            and int(st["rank"]) < int(st["unknowns"])
        ):
            dd = np.sqrt(np.clip(np.diag(F), 1e-300, None))
            w, V = np.linalg.eigh(F / np.outer(dd, dd))
            v = V[:, 0]
            top = np.argsort(-np.abs(v))[:4]
            if is_parametrised(self.structure):  # the undetermined parameters by name
                lines += describe_null_space(unc.names, w, V.T, w <= 1e-14 * w[-1])
                lines.append(
                    "Add sensors or excitations that involve them, or fix them with `with_free`."
                )
            else:
                lines.append(
                    f"The output sensitivities have rank {int(st['rank'])} < "
                    f"{int(st['unknowns'])} unknowns; the data do not determine the "
                    "combination of "
                    + ", ".join(unc.names[i] for i in top)
                    + ". Add sensors or excitations, or use a structure with fewer "
                    "parameters (known mass, parametrised model)."
                )
        if code == RESULTS.fit_not_converged._value:
            lines.append(
                f"Gauss-Newton / Levenberg-Marquardt stopped after {int(st['iterations'])} "
                f"iterations (max_steps={self.max_steps} per pass) without meeting its "
                "convergence test, or no step lowered the cost further"
                + (
                    f", at a degenerate model (output sensitivities of rank {int(st['rank'])} "
                    f"< {int(st['unknowns'])} unknowns there, full rank at the start: a local "
                    "minimum of the fit)"
                    if "start_rank" in st and int(st["rank"]) < int(st["start_rank"])
                    else ""
                )
                + ": the estimate is where the iteration stopped, not an optimum, and its "
                "uncertainty is not meaningful. "
                "This is the start's fault, not the data's: pass a start closer to the truth "
                "(`initial=` a model or another identifier's estimate, e.g. "
                "`Subspace(horizon=...)` with another horizon), or raise `max_steps`."
            )
        elif "iterations" in st:
            lines.append(f"({int(st['iterations'])} iterations, cost {float(st['cost']):.3g}.)")
        return " ".join(lines)


def _rank(fisher):
    """(condition number, numerical rank) of the column-scaled Fisher information."""
    _, Fs = scaled_inverse(fisher)
    w = _linalg.eigh(Fs)[0]
    cond = w[-1] / jnp.maximum(w[0], jnp.finfo(w.dtype).tiny)
    return cond, jnp.sum(w > 1e-14 * w[-1])


def _reweight(rms1, sig_signal):
    """Channel noise levels from the first pass's residual RMS, and whether they differ
    enough from the signal-RMS weights to need a second pass."""
    # Weights 1/sigma_c from each channel's residual RMS (the ML noise estimate),
    # normalised to the first pass's overall level: the estimate depends only on the
    # relative weights, and the convergence tests then see residuals of the same size as
    # in the first pass, also at round-off level (exact data). Ratios are floored at 1e-3
    # of the typical one.
    ratio = rms1 / sig_signal
    typical = jnp.exp(jnp.mean(jnp.log(jnp.maximum(ratio, 1e-300))))
    sig = sig_signal * jnp.maximum(ratio / jnp.maximum(typical, 1e-300), 1e-3)
    # A second pass only where the weights change by more than 25 % (noise not
    # proportional to each channel's RMS): re-weighting by less changes the estimate's
    # variance only at second order.
    rel = sig / sig_signal
    need = jnp.max(jnp.abs(jnp.log(rel / jnp.exp(jnp.mean(jnp.log(rel)))))) > np.log(1.25)
    return sig, need


# --- the default solver: Gauss-Newton on per-channel normal equations --------------------
class _Problem(eqx.Module):
    """Everything the default Gauss-Newton iteration needs (private): the model structure,
    sensors, data, and the scaling z = params / scale of the unknowns (the structure's
    solver coordinates: `Structure.from_unknowns`, log theta for positive parameters)."""

    S: Any
    sensors: Any
    d: _Data
    scale: jax.Array
    est_g0: bool = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    sim: Any = None  # a Diffrax: the response to the continuous excitations d.exc

    def _g0(self, params, k):
        n, P = self.S.n, self.S.size
        if not self.est_g0:
            return jnp.zeros(2 * n)
        return params[P + 2 * n * k : P + 2 * n * (k + 1)]

    def errors_params(self, params):
        """`errors` at the parameters (model parameters then initial states). With a
        continuous excitation the diffrax solves are forward-mode differentiable
        (`diffrax.ForwardMode`): the Jacobians, and `jax.jvp`/`jax.jacfwd` through the
        fit (the implicit function theorem's products are forward over forward)."""
        S, P = self.S, self.S.size
        out = []
        for k in range(len(self.d.Y)):
            g0 = self._g0(params, k)
            if self.sim is None:
                yk = predict(S, self.sensors, params[:P], g0, self.d.u[k], self.d.dt[k])
            else:
                yk = predict_continuous(
                    S,
                    self.sensors,
                    params[:P],
                    g0,
                    self.d.exc[k],
                    self.d.t[k],
                    self.sim,
                    forward=True,
                )
            out.append(jnp.where(self.d.mask[k], yk - self.d.Y[k], 0.0))
        return jnp.concatenate(out, axis=0)

    def to_params(self, z):
        """Solver coordinates -> parameters: the scaling, then the structure's transform
        (log coordinates of positive physical parameters; identity otherwise)."""
        p = z * self.scale
        P = self.S.size
        return jnp.concatenate([self.S.from_unknowns(p[:P]), p[P:]])

    def errors(self, z):
        """Unweighted model-minus-data errors (sum of m_k, p), zero where skipped."""
        return self.errors_params(self.to_params(z))

    def linearise(self, z):
        """Per-channel sums of squares (p,), gradients J_c^T e_c (p, Q) and Gram matrices
        J_c^T J_c (p, Q, Q) at z: any channel weighting is a weighted sum of these.

        The Jacobian is never stored as one (samples x channels) x Q matrix: the state
        tangents follow their own linear recursion T_{j+1} = Phi T_j + dPhi g_j + dGamma u_j
        (forward-mode sensitivities, exact to round-off), evaluated blockwise so that the
        sequential part is about 2 sqrt(m) small steps and the rest is matrix products;
        the channel tangents come out channel-major for the Gram matrices.

        With a continuous excitation (diffrax): JAX's forward-mode Jacobian through the
        adaptive solves (`diffrax.ForwardMode`: the exact derivative of the computed
        response; the tangents ride along the primal steps)."""
        if self.sim is not None:
            return self.linearise_reference(z)
        S, n, P = self.S, self.S.n, self.S.size
        p = self.sensors.p
        Q = z.shape[0]
        params = self.to_params(z)
        st = self.scale[:P]
        ssr = jnp.zeros(p)
        G_all = jnp.zeros((p, Q))
        N_all = jnp.zeros((p, Q, Q))
        for k in range(len(self.d.Y)):
            dt = self.d.dt[k]
            # Through the structure's transform (log coordinates of positive parameters).
            sysf = lambda zt, dt=dt: _system(S, self.sensors, S.from_unknowns(zt * st), dt)
            Phi, Gam, Cm, Dm = sysf(z[:P])
            dPhi, dGam, dCm, dDm = jax.jacfwd(sysf)(z[:P])  # trailing axis: the P parameters
            if self.est_g0:
                rows = np.concatenate([np.arange(P), P + 2 * n * k + np.arange(2 * n)])
                g0 = params[P + 2 * n * k : P + 2 * n * (k + 1)]
                T0 = jnp.concatenate(
                    [
                        jnp.zeros((P, 2 * n)),
                        jnp.diag(self.scale[P + 2 * n * k : P + 2 * n * (k + 1)]),
                    ]
                )
            else:
                rows = np.arange(P)
                g0 = jnp.zeros(2 * n)
                T0 = jnp.zeros((P, 2 * n))
            ssr_k, Gk, Nk = _sensitivity_grams(
                Phi,
                Gam,
                Cm,
                Dm,
                dPhi,
                dGam,
                dCm,
                dDm,
                T0,
                g0,
                self.d.u[k],
                self.d.Y[k],
                self.d.mask[k],
            )
            ix = np.ix_(rows, rows)
            ssr = ssr + ssr_k
            G_all = G_all.at[:, rows].add(Gk)
            N_all = N_all.at[(slice(None),) + ix].add(Nk)
        return ssr, G_all, N_all

    def linearise_reference(self, z):
        """`linearise` by JAX's forward-mode Jacobian of `errors` (the test oracle; with a
        continuous excitation, the linearisation itself)."""
        # jax.jacfwd with the primal of the same trace (one simulation, not two).
        E, J = jax.vmap(lambda t: jax.jvp(self.errors, (z,), (t,)), out_axes=(None, 2))(
            jnp.eye(z.size)
        )
        return (
            jnp.sum(E**2, axis=0),
            jnp.einsum("mp,mpq->pq", E, J),
            jnp.einsum("mpq,mps->pqs", J, J),
        )


def _system(S, sensors, theta, dt):
    """(Phi, Gamma, C, D) of the sampled model: g_{j+1} = Phi g_j + Gamma u_j and
    y_j = C g_j + D u_j for the measured channels (as `predict`)."""
    MinvK, MinvC, D1 = S.matrices(theta)
    n, r = D1.shape
    Phi, Gam = discretise(MinvK, MinvC, D1, dt)
    idx = np.asarray(sensors.dofs)
    eye, zn, zr = jnp.eye(n)[idx], jnp.zeros((idx.size, n)), jnp.zeros((idx.size, r))
    Cs, Ds = [], []
    for q in sensors.quantities:
        if q == "x":
            Cs.append(jnp.concatenate([eye, zn], axis=1))
            Ds.append(zr)
        elif q == "v":
            Cs.append(jnp.concatenate([zn, eye], axis=1))
            Ds.append(zr)
        else:
            Cs.append(jnp.concatenate([-MinvK[idx], -MinvC[idx]], axis=1))
            Ds.append(D1[idx])
    return Phi, Gam, jnp.concatenate(Cs), jnp.concatenate(Ds)


def _sensitivity_grams(Phi, Gam, Cm, Dm, dPhi, dGam, dCm, dDm, T0, g0, u, Y, mask):
    """One record's (sum of squares, J_c^T e_c, J_c^T J_c) per channel c.

    Rows of the tangents: the P model parameters (zero initial tangent, forced by dPhi g_j +
    dGamma u_j) then the record's initial-state unknowns (initial tangent T0's rows,
    unforced). Samples are processed in L blocks of length nb read "column-wise" (sample j
    = b L + i at position (i, b)); all sums over samples are order-free."""
    m, s = u.shape[0], Phi.shape[0]
    P = dPhi.shape[-1]
    Qk = T0.shape[0]
    L = max(1, int(np.ceil(np.sqrt(m))))
    nb = -(-m // L)
    pad = nb * L - m

    def step(g, uj):
        return Phi @ g + Gam @ uj, g

    _, G = jax.lax.scan(step, g0, u)  # states before each update (as `predict`)
    E = jnp.where(mask, G @ Cm.T + u @ Dm.T - Y, 0.0)

    def reorder(a):  # (m, ...) -> (L * nb, ...) in (i, b) order, zero-padded
        a = jnp.concatenate([a, jnp.zeros((pad,) + a.shape[1:], a.dtype)])
        return jnp.swapaxes(a.reshape((nb, L) + a.shape[1:]), 0, 1).reshape((nb * L,) + a.shape[1:])

    r = u.shape[1]
    blocked = lambda a: reorder(a).reshape((L, nb) + a.shape[1:])
    GU = blocked(jnp.concatenate([G, u], axis=1))  # (L, nb, s + r)
    Mr = blocked(mask.astype(G.dtype))  # (L, nb, p)
    # (s + r, P x s): row c holds d(Phi | Gamma)[:, c] for every parameter.
    W = jnp.transpose(jnp.concatenate([dPhi, dGam], axis=1), (1, 2, 0)).reshape(s + r, P * s)
    dCD = jnp.concatenate([dCm, dDm], axis=1)  # (p, s + r, P)
    zeros_g0 = jnp.zeros((nb, Qk - P, s))

    def forcing(gu):  # (nb, s + r) -> the tangents' forcing (nb, Qk, s)
        return jnp.concatenate([(gu @ W).reshape(-1, P, s), zeros_g0], axis=1)

    # 1. Within each block from a zero tangent: the tangent at the block's end.
    def local(Tl, gu):
        return Tl @ Phi.T + forcing(gu), None

    end, _ = jax.lax.scan(local, jnp.zeros((nb, Qk, s)), GU)
    # 2. The tangent at each block's start: S_{b+1} = Phi^L S_b + (block b's local end).
    PhiL = jnp.linalg.matrix_power(Phi, L)

    def blocks(Sb, endb):
        return Sb @ PhiL.T + endb, Sb

    _, Sst = jax.lax.scan(blocks, T0, end)  # (nb, Qk, s)

    # 3. Every block again from its true start: the channel tangents, channel-major.
    def full(T, xs):
        gu, mk = xs
        dy = jnp.einsum("pa,bqa->pbq", Cm, T)
        dth = jnp.einsum("bc,pcq->pbq", gu, dCD)
        dy = dy + jnp.concatenate([dth, jnp.zeros(dth.shape[:2] + (Qk - P,))], axis=2)
        return T @ Phi.T + forcing(gu), dy * mk.T[:, :, None]

    _, dY = jax.lax.scan(full, Sst, (GU, Mr))  # (L, p, nb, Qk)
    dY = jnp.swapaxes(dY, 0, 1).reshape(Cm.shape[0], L * nb, Qk)  # (p, samples, Qk)
    Er = reorder(E)
    return (
        jnp.sum(E**2, axis=0),
        jnp.einsum("pmq,mp->pq", dY, Er),
        jnp.einsum("pmq,pms->pqs", dY, dY),
    )


# Gauss-Newton stops when its step is small against the estimate's own standard errors:
# delta^T F delta <= _FISHER_TOL * Q, with F = J^T W J / s^2 the Fisher information at the
# current weights and s^2 the residual variance (a step of at most ~0.3 standard errors per
# parameter, rms). That last step is taken without a new Jacobian: what remains is
# Gauss-Newton's contraction factor times the step (about 1e-3 in the 8-DOF benchmark at
# 1 % noise, where successive values of delta^T F delta / Q were 33, 0.04, 3e-8: a
# remainder of ~1e-4 standard errors). On exact data s^2 -> 0 and this rule never fires
# early (there the predicted decrease is the whole cost); the step and residual
# tolerances below end those fits.
_FISHER_TOL = 0.1
_STEP_TOL = 1e-10  # relative + absolute, on the O(1) scaled unknowns
_EXACT_TOL = 1e-11  # residual RMS below this fraction of the signal RMS: exact data


_ALPHAS = (1.0, 0.5, 0.25, 0.125)  # fractions of the Gauss-Newton step tried
_LAMBDAS = tuple(10.0**k for k in range(-6, 3))  # Levenberg-Marquardt dampings tried


def _steps(N, g):
    """The Gauss-Newton step -N^-1 g (column-scaled: unit diagonal, 1e-14 ridge) and the
    candidate steps of one iteration: fractions of it and Levenberg-Marquardt steps
    -(N + lam diag N)^-1 g, all from one symmetric eigendecomposition."""
    dN = jnp.sqrt(jnp.diagonal(N))
    dN = jnp.where(dN > 0, dN, 1.0)
    ev, V = _linalg.eigh(N / dN[:, None] / dN[None, :])
    ev = jnp.maximum(ev, 0.0)
    b = V.T @ (g / dN)
    lams = jnp.asarray((0.0,) + _LAMBDAS)[:, None]
    steps = -((b[None, :] / (ev[None, :] + lams + 1e-14)) @ V.T) / dN[None, :]
    gn = steps[0]
    cands = jnp.concatenate([jnp.asarray(_ALPHAS)[:, None] * gn[None, :], steps[1:]])
    return gn, cands


def _gauss_newton(inputs):
    """One pass at fixed channel weights w from z0 (linearised there as lin0 when
    `started`; else the pass's first iteration linearises at z0).

    Each iteration, from one linearisation, tries the Gauss-Newton step, fractions of it
    (a line search) and Levenberg-Marquardt steps of increasing damping, and takes the one
    with the lowest cost if it lowers the cost: a residual evaluation is ~1/200 of a
    linearisation here, so a poor Gauss-Newton step (far from the optimum, along nearly
    flat directions) costs little, and the cost never increases (no divergence). The pass
    fails when no candidate lowers the cost before the convergence tests pass, or after
    `max_steps`. Returns (estimate, (last linearised z, its linearisation, steps,
    linearisations, converged, the Gram matrix at the start weighted by w_start); the
    estimate is that z plus its final Gauss-Newton step.

    `prob.linearise` is traced once, in the loop (the start's linearisation is the first
    iteration's, when not `started`): a second traced copy for the start made the fit's
    program about 16 % larger (4902 against 4122 StableHLO lines, x, v, a of a 3-DOF
    chain), all of it compile time."""
    prob, z0, lin0, started0, w, signal, w_start, n_start0 = inputs
    total = sum(jnp.sum(mk) for mk in prob.d.mask)
    Q = z0.shape[0]
    dof = jnp.maximum(total - Q, 1.0)

    def cost_at(z):
        return 0.5 * jnp.dot(w, jnp.sum(prob.errors(z) ** 2, axis=0))

    def check(z, lin):
        ssr, G, N = lin
        g, Nw = w @ G, jnp.einsum("c,cqs->qs", w, N)
        dgn, cands = _steps(Nw, g)
        cost = 0.5 * jnp.dot(w, ssr)
        s2 = 2 * cost / dof
        quad = jnp.dot(dgn, Nw @ dgn)
        small = jnp.all(jnp.abs(dgn) <= _STEP_TOL * (1 + jnp.abs(z)))
        fisher = quad <= _FISHER_TOL * Q * s2
        exact = cost <= _EXACT_TOL**2 * signal
        return small | fisher | exact, dgn, cands, cost

    def cond(state):
        z, lin, started, steps, nlin, done, ok, n_start = state
        return ~done & ((steps < prob.max_steps) | ~started)

    def body(state):
        # Not `started`: lin is a placeholder; this iteration only linearises at z.
        z, lin, started, steps, nlin, done, ok, n_start = state
        conv, _, cands, cost = check(z, lin)
        conv = started & conv
        trial = jax.vmap(cost_at)(z[None, :] + cands)
        trial = jnp.where(jnp.isfinite(trial), trial, jnp.inf)
        best = jnp.argmin(trial)
        accept = started & ~conv & (trial[best] < cost)
        znew = jnp.where(accept, z + cands[best], z)
        lin = jax.lax.cond(accept | ~started, lambda zz: prob.linearise(zz), lambda _: lin, znew)
        n_start = jnp.where(started, n_start, jnp.einsum("c,cqs->qs", w_start, lin[2]))
        return (
            znew,
            lin,
            jnp.array(True),
            steps + jnp.where(started & ~conv, 1, 0),
            nlin + accept.astype(jnp.int32),
            started & (conv | ~accept),
            conv,
            n_start,
        )

    zero = jnp.zeros((), jnp.int32)
    state = (z0, lin0, started0, zero, zero, jnp.array(False), jnp.array(False), n_start0)
    z, lin, _, steps, nlin, done, ok, n_start = jax.lax.while_loop(cond, body, state)
    # max_steps reached: converged only if the last linearisation passes the test.
    conv, dgn, _, _ = check(z, lin)
    ok = ok | (~done & conv)
    # The converged state's own Gauss-Newton step (negligible by the tests) is taken.
    root = z + jnp.where(ok, dgn, 0.0)
    return root, (z, lin, steps, nlin, ok, n_start)


def _stationarity(root, _, inputs):
    # The fixed point's condition (gradient of the weighted cost), for the implicit
    # function theorem: the estimate is differentiated through it, not through the steps.
    prob, w = inputs[0], inputs[4]
    if prob.sim is not None:
        # Diffrax: the gradient J^T W e by forward mode (diffrax.ForwardMode), so that the
        # implicit function theorem's Jacobian-vector products of it are forward over
        # forward (a reverse-mode gradient through the solve cannot be jvp'd).
        E, J = jax.vmap(lambda t: jax.jvp(prob.errors, (root,), (t,)), out_axes=(None, 2))(
            jnp.eye(root.size, dtype=root.dtype)
        )
        return jnp.einsum("mp,mpq->q", E * w[None, :], J)
    return jax.grad(lambda z: 0.5 * jnp.dot(w, jnp.sum(prob.errors(z) ** 2, axis=0)))(root)


def _solve_pass(prob, z0, lin0, started, w, signal, w_start, n_start):
    """`_gauss_newton`, differentiable in the data and weights by the implicit function
    theorem (as optimistix's own solvers)."""
    z, aux = optx.internal.implicit_jvp(
        _gauss_newton,
        _stationarity,
        (prob, z0, lin0, started, w, signal, w_start, n_start),
        frozenset(),
        lx.AutoLinearSolver(well_posed=None),
    )
    return z, jax.lax.stop_gradient(aux)


def _block_scale(S, theta0):
    # One scale per matrix block (entries of one matrix share units), so exact zeros in the
    # start (e.g. uncoupled DOFs) still move freely.
    n, r = S.n, S.r
    if S.kind == "state-space":
        sizes = [n * n, n * n, n * r]
    elif S.kind == "structural":
        sizes = [n * (n + 1) // 2] * 2
    else:
        return S.unknown_scale(theta0)
    out, start = [], 0
    for s in sizes:
        blk = theta0[start : start + s]
        rms = jnp.sqrt(jnp.mean(blk**2)) if s else jnp.array(1.0)
        out.append(jnp.full((s,), jnp.where(rms > 0, rms, 1.0)))
        start += s
    return jnp.concatenate(out)


def _state_scale(S, sensors, theta0, d):
    # RMS of each state (x_i, v_i) of the start model's forced response to the first
    # record: the size an initial state can have.
    from ._output_model import discretise

    MinvK, MinvC, D1 = S.matrices(theta0)
    Phi, Gam = discretise(MinvK, MinvC, D1, d.dt[0])

    def step(g, uj):
        return Phi @ g + Gam @ uj, g

    _, G = jax.lax.scan(step, jnp.zeros(2 * S.n), d.u[0])
    s = jnp.sqrt(jnp.mean(G**2, axis=0))
    top = jnp.max(s)
    return jnp.where(s > 1e-6 * top, s, jnp.where(top > 0, top, 1.0))


def _ljung_box(res, mask, lags: int):
    """Ljung-Box portmanteau p-value per channel (chi-square with `lags` degrees of freedom
    under white residuals)."""
    m = res.shape[0]
    L = max(1, min(lags, m // 4))
    x = jnp.where(mask, res, 0.0)
    x = x - (jnp.sum(x, axis=0) / jnp.maximum(jnp.sum(mask, axis=0), 1))[None, :]
    x = jnp.where(mask, x, 0.0)
    c0 = jnp.sum(x * x, axis=0)
    rho = (
        jnp.stack([jnp.sum(x[k:] * x[:-k], axis=0) for k in range(1, L + 1)])
        / jnp.where(c0 > 0, c0, 1.0)[None, :]
    )
    ks = jnp.arange(1, L + 1, dtype=res.dtype)[:, None]
    Qlb = m * (m + 2) * jnp.sum(rho**2 / (m - ks), axis=0)
    return jsp.gammaincc(L / 2, Qlb / 2)
