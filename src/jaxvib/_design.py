r"""Optimal excitation design: minimise a Cramér-Rao criterion over an excitation family.

The bound of [`jaxvib.cramer_rao`][] is a differentiable function of the held force
samples $u$, so the excitation that minimises the expected error of an efficient estimator
([`jaxvib.OutputError`][]) is found by gradient descent on the family's free parameters
$q$: $u(q)$ (e.g. the amplitudes and phases of a multisine), scaled onto the constraint
(force RMS, total power or peak), the Fisher information $F(u)$ and the criterion

- D-optimal: $-\log\det F$ (all estimated parameters, nuisance initial states included),
- A-optimal: $\mathrm{tr}\,\Sigma_q$, the summed bound variances of chosen quantities,
- E-optimal: $\lambda_{\max}(\Sigma_q)$, the worst direction of that bound,

with $\Sigma_q = G F^{-1} G^T$ the first-order (delta-method) covariance of the chosen
quantities (natural frequencies, damping ratios, matrix entries) relative to their prior
values. Several random starts are optimised at once under `jax.vmap` (optimistix BFGS) and
the best is returned. A set of prior models gives a robust design: the criterion averaged
over the models (vmapped), since the true structure is unknown before the test.
"""

import abc
from collections.abc import Sequence
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float, PRNGKeyArray

from . import _linalg
from ._checks import as_float
from ._excitation import AbstractExcitation, BangBang, Multisine, SweptSine
from ._identify._output_model import is_parametrised, make_structure, modal_quantities
from ._model import StructuralModel
from ._solution import RESULTS
from ._uncertainty import cramer_rao

# ---------------------------------------------------------------------------- families


class AbstractExcitationFamily(eqx.Module):
    """A family of excitations with free real parameters (a pytree of arrays).

    `init(key)` draws a random starting point, `excitation(params)` builds the jaxvib
    excitation whose criterion is differentiated (before scaling onto the constraint), and
    `applied(params)` the excitation applied in the test and evaluated for the result: the
    same one for smooth families, the hard force where `excitation` is a relaxation of it
    (bang-bang).
    """

    @abc.abstractmethod
    def init(self, key: PRNGKeyArray) -> Any: ...

    @abc.abstractmethod
    def excitation(self, params) -> Any: ...

    @abc.abstractmethod
    def applied(self, params) -> Any: ...


class MultisineFamily(AbstractExcitationFamily):
    r"""Multisines $f_c(t) = \sum_l a_{cl}\sin(\omega_l t + \phi_{cl})$ on a fixed frequency
    grid: the free parameters are every amplitude $a_{cl}$ and phase $\phi_{cl}$ of every
    channel. The grid sets the band limits.

    **Arguments:**

    - `omegas`: (L,) frequencies in rad/s (e.g. harmonics $2\pi k/T$ of the record length
      T inside the allowed band, so the multisine is periodic in the record).
    - `channels`: number of force channels r.
    """

    omegas: Float[Array, " L"]
    channels: int = eqx.field(static=True)

    def __init__(self, omegas, channels: int = 1):
        w = as_float(omegas, "omegas", ndim=1)
        if w.shape[0] < 1:
            raise ValueError("`omegas` must hold at least one frequency.")
        if not np.all(np.asarray(w) > 0):
            raise ValueError("`omegas` must be positive frequencies in rad/s.")
        if not isinstance(channels, int | np.integer) or channels < 1:
            raise ValueError(f"`channels` must be a positive int, got {channels!r}.")
        self.omegas = w
        self.channels = int(channels)

    def init(self, key):
        ka, kp = jax.random.split(key)
        shape = (self.channels, self.omegas.shape[0])
        return {
            "amplitudes": 1.0 + 0.5 * jax.random.normal(ka, shape),
            "phases": jax.random.uniform(kp, shape, minval=-jnp.pi, maxval=jnp.pi),
        }

    def schroeder(self):
        r"""Flat amplitudes with Schroeder phases $\phi_l = -\pi l(l-1)/L$ (low crest factor),
        each channel's phases shifted so the channels are not identical."""
        L = self.omegas.shape[0]
        ell = jnp.arange(1, L + 1)
        base = -jnp.pi * ell * (ell - 1) / L
        shift = 2 * jnp.pi * jnp.arange(self.channels)[:, None] * ell[None, :] / (L * self.channels)
        return {"amplitudes": jnp.ones((self.channels, L)), "phases": base[None, :] + shift}

    def excitation(self, params):
        return Multisine(params["amplitudes"], self.omegas, params["phases"])

    def applied(self, params):
        return self.excitation(params)


class SweptSineFamily(AbstractExcitationFamily):
    r"""Linear chirps from $\omega_0$ to $\omega_1$ over the record, both kept inside
    `band` by a logistic map: the free parameters are the start and end frequencies (hence
    the sweep rate $(\omega_1-\omega_0)/T$) and the phase of each channel.

    **Arguments:** `band` = (low, high) in rad/s, `duration` (s, the record length),
    `channels`.
    """

    low: float = eqx.field(static=True)
    high: float = eqx.field(static=True)
    duration: float = eqx.field(static=True)
    channels: int = eqx.field(static=True)

    def __init__(self, band, duration, channels: int = 1):
        lo, hi = _band(band)
        if not float(duration) > 0:
            raise ValueError(f"`duration` must be positive, got {duration!r}.")
        self.low, self.high, self.duration = lo, hi, float(duration)
        self.channels = int(channels)

    def init(self, key):
        return {
            "ends": jax.random.normal(key, (2, self.channels)),
            "phases": jnp.zeros(self.channels),
        }

    def excitation(self, params):
        w = self.low + (self.high - self.low) * jax.nn.sigmoid(params["ends"])
        return SweptSine(jnp.ones(self.channels), w[0], w[1], self.duration, params["phases"])

    def applied(self, params):
        return self.excitation(params)


def _band(band):
    lo, hi = (float(b) for b in band)
    if not 0 <= lo < hi:
        raise ValueError(f"`band` must be (low, high) with 0 <= low < high, got {band!r}.")
    return lo, hi


class _RelaxedBangBang(AbstractExcitation):
    """a tanh(beta sin(omega t + phi)) per channel: the smooth stand-in of a bang-bang."""

    amplitudes: Array
    omega: Array
    phases: Array
    beta: float = eqx.field(static=True)

    @property
    def r(self) -> int:
        return self.amplitudes.shape[0]

    def __call__(self, t):
        return self.amplitudes * jnp.tanh(self.beta * jnp.sin(self.omega * t + self.phases))


class BangBangFamily(AbstractExcitationFamily):
    r"""Bang-bang (rectangular wave) forces $f_c(t) = a_c\,\mathrm{sign}(\sin(\omega_c t +
    \phi_c))$, the paper's second excitation type: the free parameters are each channel's
    switching frequency $\omega_c$ (kept inside `band` by a logistic map; the force switches
    every $\pi/\omega_c$ seconds) and phase $\phi_c$ (where the switches fall).

    The sign is not differentiable, and the held samples of a hard bang-bang are piecewise
    constant in $\omega_c, \phi_c$ (zero gradient almost everywhere). The gradient is taken
    through the smooth relaxation $a_c \tanh(\beta \sin(\omega_c t + \phi_c))$ (`excitation`),
    which is within $1-\tanh(\beta s)$ of the hard force where $|\sin| \ge s$ (with the default
    $\beta = 10$: to 1e-4 wherever $|\sin| \ge 0.5$, two thirds of the time, and to 1% wherever
    $|\sin| \ge 0.27$, 83% of the time; the rest is the smooth ramp through each switch,
    where the gradient comes from); the hard [`jaxvib.BangBang`][] (`applied`) is what the
    design returns, scores and Monte Carlo studies simulate. Every held sample of a
    bang-bang is $\pm a_c$, so its RMS equals its peak: the crest factor is 1, the lowest of
    any excitation.

    **Arguments:** `band` = (low, high) switching frequencies in rad/s, `channels`, `beta`
    (the relaxation's sharpness, default 10).
    """

    low: float = eqx.field(static=True)
    high: float = eqx.field(static=True)
    channels: int = eqx.field(static=True)
    beta: float = eqx.field(static=True)

    def __init__(self, band, channels: int = 1, beta: float = 10.0):
        lo, hi = _band(band)
        if lo <= 0:
            raise ValueError(f"`band` must have a positive low end (rad/s), got {band!r}.")
        if not isinstance(channels, int | np.integer) or channels < 1:
            raise ValueError(f"`channels` must be a positive int, got {channels!r}.")
        if not float(beta) > 0:
            raise ValueError(f"`beta` must be positive, got {beta!r}.")
        self.low, self.high = lo, hi
        self.channels, self.beta = int(channels), float(beta)

    def init(self, key):
        kw, kp = jax.random.split(key)
        return {
            "omegas": jax.random.normal(kw, (self.channels,)),
            "phases": jax.random.uniform(kp, (self.channels,), minval=-jnp.pi, maxval=jnp.pi),
        }

    def params_of(self, omega, phases=None):
        """The parameters of the bang-bang with switching frequencies `omega` (rad/s,
        strictly inside `band`) and `phases` (default zeros): e.g. a paper-style start."""
        w = jnp.broadcast_to(jnp.asarray(omega, dtype=jnp.float64), (self.channels,))
        if not np.all((np.asarray(w) > self.low) & (np.asarray(w) < self.high)):
            raise ValueError(
                f"`omega` must lie strictly inside the band ({self.low}, {self.high})."
            )
        x = (w - self.low) / (self.high - self.low)
        ph = jnp.zeros(self.channels) if phases is None else jnp.asarray(phases, jnp.float64)
        return {"omegas": jnp.log(x / (1 - x)), "phases": jnp.broadcast_to(ph, (self.channels,))}

    def _omega(self, params):
        return self.low + (self.high - self.low) * jax.nn.sigmoid(params["omegas"])

    def excitation(self, params):
        ones = jnp.ones(self.channels)
        return _RelaxedBangBang(ones, self._omega(params), params["phases"], self.beta)

    def applied(self, params):
        return BangBang(jnp.ones(self.channels), self._omega(params), params["phases"])


# ------------------------------------------------------------------------- constraints


class AbstractConstraint(eqx.Module):
    """Scales held force samples u (m, r) onto the constraint: `scale(u)` -> (r,) factors."""

    @abc.abstractmethod
    def scale(self, u) -> Array: ...


def _per_channel(value, name):
    v = as_float(value, name)
    if v.ndim > 1 or not np.all(np.asarray(v) > 0):
        raise ValueError(f"`{name}` must be a positive number or one per force channel.")
    return v


class ForceRMS(AbstractConstraint):
    """Each force channel has RMS `rms` (N; scalar or one per channel) over the record."""

    rms: Array

    def __init__(self, rms):
        self.rms = _per_channel(rms, "rms")

    def scale(self, u):
        return self.rms / jnp.sqrt(jnp.mean(u**2, axis=0))


class ForcePeak(AbstractConstraint):
    """Each force channel peaks at `peak` (N; scalar or per channel): max |u| = peak."""

    peak: Array

    def __init__(self, peak):
        self.peak = _per_channel(peak, "peak")

    def scale(self, u):
        return self.peak / jnp.max(jnp.abs(u), axis=0)


class TotalPower(AbstractConstraint):
    """The mean squared force summed over the channels equals `power` (N^2); the split
    between the channels is free (part of the design). With one channel per candidate
    force location (the model's B) this is force placement as a relaxed weighting: the
    design shares the power between the locations (a location left with no power makes
    its column of D1 unidentifiable, so the state-space bound keeps every channel on)."""

    power: Array

    def __init__(self, power):
        self.power = _per_channel(power, "power")
        if self.power.ndim != 0:
            raise ValueError("`power` must be a scalar (N^2).")

    def scale(self, u):
        s = jnp.sqrt(self.power / jnp.sum(jnp.mean(u**2, axis=0)))
        return jnp.broadcast_to(s, (u.shape[1],))


# --------------------------------------------------------------------------- criteria

QUANTITY_NAMES = ("frequencies", "damping_ratios")


class AbstractCriterion(eqx.Module):
    """A scalar to minimise, from the bound `crb` ([`jaxvib.Uncertainty`][]) and the
    relative-quantity covariance `cov_q` (None when the criterion does not need it)."""

    quantities: eqx.AbstractVar[tuple[str, ...]]
    # Positive criteria are optimised on a log scale (scale-free convergence tests).
    positive: ClassVar[bool]

    @abc.abstractmethod
    def __call__(self, crb, cov_q) -> Array: ...


def _check_quantities(quantities):
    quantities = (quantities,) if isinstance(quantities, str) else tuple(quantities)
    if not quantities:
        raise ValueError("`quantities` must name at least one quantity.")
    return quantities


class DOptimal(AbstractCriterion):
    r"""$-\log\det F$ over every estimated parameter (nuisance initial states included);
    invariant to the parameters' units."""

    quantities: tuple[str, ...] = eqx.field(static=True, default=())
    positive: ClassVar[bool] = False

    def __call__(self, crb, cov_q):
        w, _ = _linalg.eigh(_scaled(crb.fisher))
        d = jnp.diag(crb.fisher)
        return -(jnp.sum(jnp.log(w)) + jnp.sum(jnp.log(d)))


class AOptimal(AbstractCriterion):
    r"""$\mathrm{tr}\,\Sigma_q$: the sum of the squared relative bound standard errors of
    `quantities` (any of `"frequencies"`, `"damping_ratios"` (per mode, relative to the
    prior value), the estimated matrices, e.g. `"MinvK"` or `"K"` (each entry's standard
    error relative to the matrix's Frobenius norm), and for a parametrised model
    `"parameters"` (each physical parameter's standard error relative to its nominal
    value)).

    **Structures with rigid-body modes or repeated frequencies** (the paper's free-free
    truss: three zero eigenvalues and the triple mode at 0.8485 rad/s). The modal
    quantities are ill-posed there: a rigid-body mode has no damping ratio and a zero
    frequency to be relative to, and inside a repeated eigenvalue the individual
    eigenvalues are not differentiable functions of the parameters (only their mean is),
    so the A- and E-criteria on `"frequencies"`/`"damping_ratios"` are undefined, and a
    D-criterion over a state-space structure with estimated initial states meets the
    directions that accelerations cannot see (a rigid-body displacement or velocity at
    t = 0 produces no acceleration). Use `AOptimal("parameters")` on a parametrised model instead (e.g.
    [`jaxvib.parametrised_truss`][]: bar stiffnesses, lumped masses, bar dashpots): it
    bounds the physical parameters, depends on no eigen-derivative, and stays finite
    through the rigid-body zeros and the repeated mode. The rigid-body motion must be
    excited for the masses to be identified: each rigid-body mode $\phi$ (with
    $K\phi = C\phi = 0$) responds to the force at every frequency with the modal
    acceleration $\phi^T B f / \phi^T M \phi$, so with accelerometers it needs a net force
    and moment from the force locations, not a low-frequency band; the stiffnesses and
    dashpots need the elastic response. Which frequencies and channels carry the force is
    the design's answer (notebook `10_excitation_design`): for the truss it puts the force
    around and between the elastic modes (nonresonant frequencies identify as well, as the
    paper found) and almost none below the first elastic mode. Use
    `initial_state="known"` (a test from rest, as `OutputError(initial_state="zero")`
    estimates), so that the unobservable rigid-body initial state is not a nuisance
    parameter of a singular Fisher information.
    """

    quantities: tuple[str, ...] = eqx.field(static=True)
    positive: ClassVar[bool] = True

    def __init__(self, quantities=QUANTITY_NAMES):
        self.quantities = _check_quantities(quantities)

    def __call__(self, crb, cov_q):
        return jnp.trace(cov_q)


class EOptimal(AbstractCriterion):
    r"""$\lambda_{\max}(\Sigma_q)$: the largest eigenvalue of the relative bound covariance
    of `quantities` (as for [`jaxvib.AOptimal`][]): the worst-determined combination."""

    quantities: tuple[str, ...] = eqx.field(static=True)
    positive: ClassVar[bool] = True

    def __init__(self, quantities=QUANTITY_NAMES):
        self.quantities = _check_quantities(quantities)

    def __call__(self, crb, cov_q):
        return _linalg.eigh(cov_q)[0][-1]


def _scaled(F):
    d = jnp.sqrt(jnp.diag(F))
    return F / d[:, None] / d[None, :]


# ------------------------------------------------------------------------ evaluation


class _Problem(eqx.Module):
    ts: Array
    noise: Any
    sensors: tuple[str, ...] = eqx.field(static=True)
    dofs: Any = eqx.field(static=True)
    structure: str = eqx.field(static=True)
    initial_state: str = eqx.field(static=True)


def _relative_quantities(model, structure, theta, quantities):
    """Values of the chosen quantities divided by their prior values (or by the matrix's
    Frobenius norm), as a function of theta, for the delta method."""
    if is_parametrised(model):
        true = model.model(jnp.asarray(model.theta, dtype=jnp.float64))
        S = make_structure(model, n=true.n, r=true.r)
    else:
        S = make_structure(structure, n=model.n, r=model.r, known_mass=model.M, B=model.B)
    mats0 = S.estimates(theta)
    names = QUANTITY_NAMES + (("parameters",) if S.kind == "parametrised" else ())
    for q in quantities:
        if q not in names and q not in mats0:
            raise ValueError(
                f"Unknown quantity {q!r}: choose from {names + tuple(mats0)} "
                f"(the matrices this structure estimates; 'parameters' for a parametrised "
                f"model)."
            )
    modal = any(q in QUANTITY_NAMES for q in quantities)
    if modal:
        _, w0, z0 = modal_quantities(S, theta)

    def values(th):
        if modal:
            _, w, z = modal_quantities(S, th)
        mats = S.estimates(th)
        out = []
        for q in quantities:
            if q == "parameters":
                out.append(th / theta)
            elif q == "frequencies":
                out.append(w / w0)
            elif q == "damping_ratios":
                out.append(z / z0)
            else:
                out.append(jnp.ravel(mats[q]) / jnp.linalg.norm(mats0[q]))
        return jnp.concatenate(out)

    return values


def _evaluate(model, u, problem: _Problem, criterion: AbstractCriterion):
    crb = cramer_rao(
        model,
        u,
        problem.ts,
        noise=problem.noise,
        quantities=problem.sensors,
        dofs=problem.dofs,
        structure=problem.structure,
        initial_state=problem.initial_state,
    )
    cov_q = None
    if criterion.quantities:
        values = _relative_quantities(model, problem.structure, crb.theta, criterion.quantities)
        G = jax.jacfwd(values)(crb.theta)
        P = crb.theta.shape[0]
        cov_q = G @ crb.covariance[:P, :P] @ G.T
        cov_q = (cov_q + cov_q.T) / 2
    return criterion(crb, cov_q)


def _held(excitation, ts):
    dt = ts[1] - ts[0]
    return excitation.sample(ts + dt / 2)


def _check_parameters(models, criterion):
    """'parameters' are relative to the nominal values: those must be nonzero."""
    if "parameters" not in criterion.quantities:
        return
    for mdl in models if isinstance(models, list | tuple) else [models]:
        if not is_parametrised(mdl):
            raise ValueError(
                "The quantity 'parameters' needs a parametrised model (e.g. "
                "jaxvib.parametrised_truss()), whose physical parameters are bounded."
            )
        t0 = np.asarray(mdl.theta, dtype=float)
        free = np.asarray(getattr(mdl, "free", None) or [True] * t0.size, dtype=bool)
        if np.any((t0 == 0) & free):  # only the free parameters are bounded
            names = getattr(mdl, "names", None) or [f"theta[{i + 1}]" for i in range(t0.size)]
            zero = [names[i] for i in np.flatnonzero((t0 == 0) & free)]
            raise ValueError(
                f"'parameters' are bounded relative to their nominal values, but {zero} are "
                "zero; leave them out of the parametrisation or bound 'M', 'C', 'K' instead."
            )


def _stack_models(model):
    """A single model, or a sequence of models of one shape stacked for the robust design."""
    if isinstance(model, Sequence) and not isinstance(model, str):
        if len(model) == 0:
            raise ValueError("`model` as a sequence must hold at least one prior model.")
        for i, mdl in enumerate(model):
            if not isinstance(mdl, StructuralModel):
                raise TypeError(
                    f"`model[{i}]` must be a StructuralModel for a robust design, got "
                    f"{type(mdl).__name__}."
                )
            if (mdl.n, mdl.r) != (model[0].n, model[0].r):
                raise ValueError(
                    f"`model[{i}]` has (n, r) = ({mdl.n}, {mdl.r}) but `model[0]` has "
                    f"({model[0].n}, {model[0].r}); the prior models must share n and r."
                )
        return jax.tree.map(lambda *xs: jnp.stack(xs), *model), True
    return model, False


def excitation_criterion(
    model,
    excitation,
    ts,
    *,
    noise,
    criterion: AbstractCriterion = AOptimal(),
    constraint: AbstractConstraint | None = None,
    quantities=("a",),
    dofs=None,
    structure: str = "state-space",
    initial_state: str = "estimate",
) -> Array:
    """The design criterion of one excitation (for comparing designs at equal force).

    `excitation` is a jaxvib excitation (held at the midpoints of the intervals of `ts`,
    as `ZeroOrderHold()` simulates) or an (m, r) array of held samples; with a
    `constraint` the samples are first scaled onto it (e.g. `ForceRMS(1.0)`: equal force
    RMS). A sequence of prior models gives the mean criterion over them. The other
    arguments are those of [`jaxvib.design_excitation`][].
    """
    ts = as_float(ts, "ts", ndim=1)
    if hasattr(excitation, "sample"):
        u = _held(excitation, ts)
    else:
        u = as_float(excitation, "excitation")
        u = u[:, None] if u.ndim == 1 else u
    if constraint is not None:
        u = u * constraint.scale(u)[None, :]
    problem = _Problem(ts, noise, _sensor_tuple(quantities), _dofs(dofs), structure, initial_state)
    _check_parameters(model, criterion)
    models, robust = _stack_models(model)
    return _criterion_jit(models, u, problem, criterion, robust)


@eqx.filter_jit
def _criterion_jit(models, u, problem, criterion, robust):
    if robust:
        return jnp.mean(jax.vmap(lambda mdl: _evaluate(mdl, u, problem, criterion))(models))
    return _evaluate(models, u, problem, criterion)


def _sensor_tuple(quantities):
    return (quantities,) if isinstance(quantities, str) else tuple(quantities)


def _dofs(dofs):
    return None if dofs is None else tuple(int(i) for i in np.ravel(dofs))


# ------------------------------------------------------------------------- solution


class ExcitationDesign(eqx.Module):
    """Result of [`jaxvib.design_excitation`][].

    **Fields:**

    - `excitation`: the designed excitation (the family's `applied` excitation, e.g. the
      hard [`jaxvib.BangBang`][] of a [`jaxvib.BangBangFamily`][], already scaled onto the
      constraint: its held samples satisfy it exactly).
    - `params`: the family's parameters of the best start (before the constraint scaling).
    - `value`: the criterion of the design (of the applied excitation; lower is better).
    - `start_values`: (starts,) the final criterion of every start.
    - `result`: a [`jaxvib.RESULTS`][] code: `successful` when the best start's optimiser
      converged, else the optimiser's code (the design is still the best found).
    - `stats`: `initial_values` (starts,) the criterion of each start (a start whose
      optimum scores worse on the applied excitation is kept as it was, so
      `start_values <= initial_values`), `steps` (starts,) BFGS iterations,
      `best_start`, `starts`.
    """

    excitation: Any
    params: Any
    value: Array
    start_values: Array
    result: RESULTS
    stats: dict[str, Any]


def design_excitation(
    model,
    ts,
    family: AbstractExcitationFamily,
    *,
    noise,
    criterion: AbstractCriterion = AOptimal(),
    constraint: AbstractConstraint | None = None,
    quantities=("a",),
    dofs=None,
    structure: str = "state-space",
    initial_state: str = "estimate",
    starts: int = 4,
    key: PRNGKeyArray,
    init=None,
    solver=None,
    max_steps: int = 200,
) -> ExcitationDesign:
    r"""Design the excitation of a test by minimising a Cramér-Rao criterion.

    $\min_q\ \Psi\big(F(s(u(q))\,u(q))\big)$: the family's parameters $q$ give held force
    samples $u(q)$, the constraint's factors $s$ scale them onto it (so every candidate
    meets it exactly), $F$ is the Fisher information of [`jaxvib.cramer_rao`][] for the
    prior `model`, and $\Psi$ the criterion ([`jaxvib.DOptimal`][], [`jaxvib.AOptimal`][],
    [`jaxvib.EOptimal`][]). `starts` random starts (plus `init` where given) run
    optimistix BFGS at once under `jax.vmap`; the best is returned. Pure JAX in the
    parameters (the whole optimisation can sit under `jax.jit`).

    **Arguments:**

    - `model`: the prior [`jaxvib.StructuralModel`][] (nominal or identified), a
      parametrised model, or a sequence of StructuralModels of one shape (robust design:
      the criterion averaged over the plausible models, vmapped).
    - `ts`: (m,) uniformly spaced sample times (record length and sampling).
    - `family`: the excitation family and its free parameters, e.g.
      [`jaxvib.MultisineFamily`][] (amplitudes and phases per channel on a frequency grid:
      the band limits), [`jaxvib.SweptSineFamily`][], [`jaxvib.BangBangFamily`][]
      (switching frequencies and phases; optimised through a smooth relaxation, scored
      and returned as the hard bang-bang).
    - `noise`: per-channel noise standard deviations (p,) or a
      [`jaxvib.GaussianNoise`][]. Use absolute sensor noise: with relative noise the
      bound ignores the force level, and the design only shapes the spectrum.
    - `criterion`: what to minimise (default A-optimal on the natural frequencies and
      damping ratios).
    - `constraint`: [`jaxvib.ForceRMS`][] (default 1 N per channel),
      [`jaxvib.ForcePeak`][] or [`jaxvib.TotalPower`][].
    - `quantities`, `dofs`, `structure`, `initial_state`: the measured channels and the
      estimator's model, as for `cramer_rao`.
    - `starts`: number of random starts; `key`: their PRNG key.
    - `init`: optional family parameters used as one more start (e.g.
      `family.schroeder()`), so the design is never worse than that excitation.
    - `solver`: an optimistix minimiser (default `optx.BFGS(rtol=1e-6, atol=1e-8)`);
      `max_steps` its iteration limit.

    **Returns:** an [`jaxvib.ExcitationDesign`][].

    **Example:**

    ```python
    T = 40.0; ts = jnp.arange(800) * T / 800
    fam = jaxvib.MultisineFamily(2 * jnp.pi * jnp.arange(1, 25) / T)
    des = jaxvib.design_excitation(chain, ts, fam, noise=1e-3 * jnp.ones(3),
                                   constraint=jaxvib.ForceRMS(1.0), key=jax.random.key(0))
    des.excitation            # a Multisine with 1 N RMS held samples
    ```
    """
    if constraint is None:  # built here: no JAX array at import time
        constraint = ForceRMS(1.0)
    if not isinstance(family, AbstractExcitationFamily):
        raise TypeError(
            f"`family` must be a jaxvib excitation family (e.g. MultisineFamily), got "
            f"{type(family).__name__}."
        )
    if not isinstance(criterion, AbstractCriterion):
        raise TypeError(
            f"`criterion` must be DOptimal(), AOptimal(...) or EOptimal(...), got "
            f"{type(criterion).__name__}."
        )
    if not isinstance(constraint, AbstractConstraint):
        raise TypeError(
            f"`constraint` must be ForceRMS, ForcePeak or TotalPower, got "
            f"{type(constraint).__name__}."
        )
    if not isinstance(starts, int | np.integer) or starts < 1:
        raise ValueError(f"`starts` must be a positive int, got {starts!r}.")
    ts = as_float(ts, "ts", ndim=1)
    _check_parameters(model, criterion)
    models, robust = _stack_models(model)
    problem = _Problem(ts, noise, _sensor_tuple(quantities), _dofs(dofs), structure, initial_state)
    params0 = jax.vmap(family.init)(jax.random.split(key, starts))
    if init is not None:
        params0 = jax.tree.map(
            lambda a, b: jnp.concatenate([jnp.asarray(b, a.dtype)[None], a]), params0, init
        )
    total = starts + (init is not None)
    if solver is None:
        solver = optx.BFGS(rtol=1e-6, atol=1e-8)

    p_best, finals, results, steps, initial, best = _optimise(
        models, params0, problem, family, criterion, constraint, solver, max_steps, robust
    )
    applied = family.applied(p_best)
    exc = _scale_excitation(applied, constraint.scale(_held(applied, ts)))
    result = RESULTS.where(
        jnp.isfinite(finals[best]),
        jax.tree.map(lambda a: a[best], results),
        RESULTS.nonlinear_divergence,
    )
    return ExcitationDesign(
        excitation=exc,
        params=p_best,
        value=finals[best],
        start_values=finals,
        result=result,
        stats={"initial_values": initial, "steps": steps, "best_start": best, "starts": total},
    )


@eqx.filter_jit
def _optimise(models, params0, problem, family, criterion, constraint, solver, max_steps, robust):
    ts = problem.ts

    def criterion_of(exc):
        u = _held(exc, ts)
        u = u * constraint.scale(u)[None, :]
        if robust:
            vals = jax.vmap(lambda mdl: _evaluate(mdl, u, problem, criterion))(models)
            return jnp.mean(vals)
        return _evaluate(models, u, problem, criterion)

    def scaled(params, args):
        v = criterion_of(family.excitation(params))
        return jnp.log(v) if criterion.positive else v

    def applied(params):
        v = criterion_of(family.applied(params))
        return jnp.where(jnp.isfinite(v), v, jnp.inf)

    def run(p0):
        sol = optx.minimise(scaled, solver, p0, max_steps=max_steps, throw=False)
        # Scored on the applied excitation (the hard bang-bang where the family relaxes
        # it): a start whose optimum scores worse than the start itself keeps the start.
        v0, v1 = applied(p0), applied(sol.value)
        keep = v1 <= v0
        value = jax.tree.map(lambda a, b: jnp.where(keep, a, b), sol.value, p0)
        return value, jnp.minimum(v0, v1), v0, RESULTS.promote(sol.result), sol.stats["num_steps"]

    values, finals, initial, results, steps = jax.vmap(run)(params0)
    best = jnp.argmin(finals)
    p_best = jax.tree.map(lambda a: a[best], values)
    return p_best, finals, results, steps, initial, best


def _scale_excitation(exc, s):
    """The same excitation with channel amplitudes multiplied by s (r,)."""
    if isinstance(exc, Multisine):
        return Multisine(exc.amplitudes * s[:, None], exc.omegas, exc.phases)
    if isinstance(exc, SweptSine):
        return SweptSine(exc.amplitudes * s, exc.omega0, exc.omega1, exc.duration, exc.phases)
    if isinstance(exc, BangBang):
        return BangBang(exc.amplitudes * s, exc.omega, exc.phases)
    raise TypeError(f"Cannot scale an excitation of type {type(exc).__name__}.")


__all__ = [
    "AOptimal",
    "BangBangFamily",
    "DOptimal",
    "EOptimal",
    "ExcitationDesign",
    "ForcePeak",
    "ForceRMS",
    "MultisineFamily",
    "SweptSineFamily",
    "TotalPower",
    "design_excitation",
    "excitation_criterion",
]
