"""Identification using orthogonal polynomials (Eqs. 15-21): the paper's Chebyshev results.

The paper: harmonic excitation works for the spring-mass damper and the cantilever beam;
with swept-sine forcing the orthogonal identifier recovers the truss accurately; with
bang-bang forcing it does not ("the orthogonal polynomials are unable to represent the
accelerations satisfactorily"). Each case is simulated from a nonzero initial state and
identified from accelerations and forces only; the initial conditions are estimated too.
For bang-bang the check is that jaxvib *flags* the failure (series_not_converged).
"""

import jax.numpy as jnp
import numpy as np

from .. import systems
from .._excitation import BangBang, Harmonic, SweptSine
from .._identify import Chebyshev, identify
from .._measure import measure
from .._model import StateSpaceModel
from .._simulate import simulate
from .._solution import RESULTS
from ._report import Check, Report

# Noise-free identification through the series: relative errors of M^-1 K, M^-1 C, and
# absolute errors of the determined parts of x0, v0.
MODEL_RTOL = 1e-7
IC_ATOL = 1e-8


def _cases():
    rng = np.random.default_rng(2)
    chain = systems.spring_mass_chain(B=np.eye(8)[:, 7:8])
    beam = systems.cantilever_beam(actuators=[3.0])
    truss = systems.plane_truss()
    sweep = SweptSine(
        jnp.ones(8),
        rng.uniform(0.05, 0.4, 8),
        rng.uniform(1.0, 1.6, 8),
        40.0,
        rng.uniform(0, 2 * np.pi, 8),
    )
    bang = BangBang(jnp.ones(8), np.linspace(0.2, 1.0, 8), rng.uniform(0, 2 * np.pi, 8))
    return [
        ("spring-mass, 1 harmonic", chain, Harmonic(jnp.ones(1), 0.5), 60.0, 1001, 0.1),
        ("beam, 1 harmonic", beam, Harmonic(jnp.ones(1), 50.0), 0.3, 3001, 1e-3),
        ("truss, 8 swept sines", truss, sweep, 40.0, 1201, 0.1),
        ("truss, 8 bang-bang", truss, bang, 40.0, 1201, 0.1),
    ]


def run() -> Report:
    rep = Report("Chebyshev identification (Eqs. 15-21), accelerations and forces only")
    rep.lines.append(
        f"{'case':<26} {'degree':>6} {'exp.resid':>9} {'M^-1K':>9} {'M^-1C':>9} "
        f"{'x0 err':>9} {'v0 err':>9} {'undet':>5}  result"
    )
    rng = np.random.default_rng(7)
    for label, model, exc, T, m, scale in _cases():
        n = model.n
        x0, v0 = scale * rng.normal(size=n), scale * rng.normal(size=n)
        rec = simulate(model, exc, jnp.linspace(0.0, T, m), x0=x0, v0=v0)
        sol = identify(measure(rec, quantities=("a", "f")), Chebyshev(), throw=False)
        ref = StateSpaceModel.from_structural(model)
        err = lambda a, b: float(np.linalg.norm(np.asarray(a) - b) / np.linalg.norm(b))
        eK, eC = err(sol.model.MinvK, ref.MinvK), err(sol.model.MinvC, ref.MinvC)
        Px = np.asarray(sol.stats["x0_undetermined"])
        Pv = np.asarray(sol.stats["v0_undetermined"])
        xe, ve = (np.asarray(c) for c in sol.initial_conditions)
        ex = float(np.max(np.abs(xe - (x0 - Px @ x0))))
        ev = float(np.max(np.abs(ve - (v0 - Pv @ v0))))
        res = float(sol.stats["expansion_residual"])
        deg = int(sol.stats["degree"])
        flagged = sol.result == RESULTS.series_not_converged
        word = (
            "series_not_converged"
            if flagged
            else ("successful" if sol.result == RESULTS.successful else "failed")
        )
        rep.lines.append(
            f"{label:<26} {deg:6d} {res:9.2e} {eK:9.2e} {eC:9.2e} {ex:9.2e} {ev:9.2e} "
            f"{round(np.trace(Px)):5d}  {word}"
        )
        if "bang" in label:
            # The paper: not accurate. jaxvib must say so rather than return it silently.
            rep.add(Check(f"{label}: flagged series_not_converged", float(flagged), 1.0, 0.0))
            rep.add(Check(f"{label}: expansion residual > 1e-3", float(res > 1e-3), 1.0, 0.0))
            continue
        rep.add(Check(f"{label}: successful", float(sol.result == RESULTS.successful), 1.0, 0.0))
        rep.add(Check(f"{label}: M^-1 K", eK, None, MODEL_RTOL, "abs", 0.0))
        rep.add(Check(f"{label}: M^-1 C", eC, None, MODEL_RTOL, "abs", 0.0))
        rep.add(Check(f"{label}: x0", ex, None, IC_ATOL, "abs", 0.0))
        rep.add(Check(f"{label}: v0", ev, None, IC_ATOL, "abs", 0.0))
    rep.lines.append(
        "Errors are relative (M^-1 K, M^-1 C) and absolute max (x0, v0, their parts not in "
        "the rigid-body null space: 'undet' directions are unobservable from accelerations). "
        f"Tolerances: {MODEL_RTOL:g} relative, {IC_ATOL:g} absolute; the paper prints no "
        "numbers for this section."
    )
    return rep
