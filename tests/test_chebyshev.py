"""Chebyshev (orthogonal-polynomial) identification, Eqs. (15)-(21)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpy.polynomial import chebyshev as npcheb

import jaxvib as jv
from helpers import rel_err
from jaxvib._identify import _chebyshev as cheb

# Noise-free identification through the series: the "<= 1e-7 relative" (the
# series and its integrals carry round-off of ~1e-14 relative into a regression with
# condition numbers of 1e6-1e7) and initial conditions to 1e-8 absolute.
SERIES_RTOL = 1e-7
IC_ATOL = 1e-8
QUANTITIES = {"acceleration": "a", "velocity": "v", "displacement": "x"}


@pytest.fixture(scope="module")
def chain():
    # One harmonic force on the tip mass, nonzero initial state: the transient carries
    # every mode, so the state-space regression has full rank (19 unknowns per row).
    model = jv.systems.spring_mass_chain(B=np.eye(8)[:, 7:8])
    rng = np.random.default_rng(1)
    x0, v0 = 0.1 * rng.normal(size=8), 0.1 * rng.normal(size=8)
    rec = jv.simulate(
        model, jv.Harmonic(jnp.ones(1), 0.5), jnp.linspace(0.0, 60.0, 801), x0=x0, v0=v0
    )
    return model, rec, x0, v0


@pytest.fixture(scope="module")
def truss():
    # Eight swept sines, each with its own start/end frequency and phase.
    model = jv.systems.plane_truss()
    rng = np.random.default_rng(0)
    T = 40.0
    exc = jv.SweptSine(
        jnp.ones(8),
        rng.uniform(0.05, 0.4, 8),
        rng.uniform(1.0, 1.6, 8),
        T,
        rng.uniform(0, 2 * np.pi, 8),
    )
    x0, v0 = 0.1 * rng.normal(size=8), 0.1 * rng.normal(size=8)
    rec = jv.simulate(model, exc, jnp.linspace(0.0, T, 901), x0=x0, v0=v0)
    return model, rec, x0, v0


def _check(model, rec, x0, v0, quantity, rigid=0):
    data = jv.measure(rec, quantities=(QUANTITIES[quantity], "f"))
    sol = jv.identify(data, jv.Chebyshev())
    ref = jv.StateSpaceModel.from_structural(model)
    assert sol.result == jv.RESULTS.successful
    assert rel_err(sol.model.MinvK, ref.MinvK) <= SERIES_RTOL
    assert rel_err(sol.model.MinvC, ref.MinvC) <= SERIES_RTOL
    assert rel_err(sol.model.D1, ref.D1) <= SERIES_RTOL
    # Rigid-body components of x0 (and of v0 from accelerations) leave no trace in the
    # accelerations: the estimate is the part orthogonal to them, and stats say which.
    Px, Pv = np.asarray(sol.stats["x0_undetermined"]), np.asarray(sol.stats["v0_undetermined"])
    want_x = {"acceleration": rigid, "velocity": rigid, "displacement": 0}[quantity]
    want_v = {"acceleration": rigid, "velocity": 0, "displacement": 0}[quantity]
    assert round(np.trace(Px)) == want_x and round(np.trace(Pv)) == want_v
    xe, ve = (np.asarray(c) for c in sol.initial_conditions)
    np.testing.assert_allclose(xe, x0 - Px @ x0, rtol=0, atol=IC_ATOL)
    np.testing.assert_allclose(ve, v0 - Pv @ v0, rtol=0, atol=IC_ATOL)
    assert float(sol.stats["expansion_residual"]) < 1e-12
    assert int(sol.stats["degree"]) < int(sol.stats["max_degree"])
    return sol


@pytest.mark.parametrize("quantity", list(QUANTITIES))
def test_chain_single_harmonic(chain, quantity):
    model, rec, x0, v0 = chain
    sol = _check(model, rec, x0, v0, quantity)
    assert int(sol.stats["rank"]) == int(sol.stats["unknowns"])


@pytest.mark.parametrize("quantity", list(QUANTITIES))
def test_truss_swept_sine(truss, quantity):
    model, rec, x0, v0 = truss
    sol = _check(model, rec, x0, v0, quantity, rigid=3)
    # The three rigid-body modes (Table 1's zeros) come out of M^-1 K.
    w = np.sort(np.asarray(sol.model.natural_frequencies()))
    np.testing.assert_allclose(w[:3], 0.0, atol=1e-5)
    np.testing.assert_allclose(w[3:], np.asarray(model.natural_frequencies())[3:], rtol=1e-7)


def test_truss_bang_bang_is_flagged():
    model = jv.systems.plane_truss()
    rng = np.random.default_rng(0)
    exc = jv.BangBang(jnp.ones(8), np.linspace(0.2, 1.0, 8), rng.uniform(0, 2 * np.pi, 8))
    rec = jv.measure(jv.simulate(model, exc, jnp.linspace(0.0, 40.0, 601)), quantities=("a", "f"))
    sol = jv.identify(rec, jv.Chebyshev(), throw=False)
    assert sol.result == jv.RESULTS.series_not_converged
    assert float(sol.stats["expansion_residual"]) > 1e-3
    with pytest.raises(jv.IdentificationError, match="smooth excitation"):
        jv.identify(rec, jv.Chebyshev())


def test_series_recurrences_match_numpy():
    rng = np.random.default_rng(3)
    c = rng.normal(size=(9, 2))
    np.testing.assert_allclose(
        cheb.integration_matrix(9) @ c, npcheb.chebint(c, lbnd=-1), atol=1e-15
    )
    np.testing.assert_allclose(
        cheb.differentiation_matrix(9) @ c, np.r_[npcheb.chebder(c), np.zeros((1, 2))], atol=1e-13
    )
    tau = np.linspace(-1, 1, 50)
    np.testing.assert_allclose(
        cheb.basis(jnp.asarray(tau), 9), npcheb.chebvander(tau, 8), atol=1e-14
    )
    # Physical-time chain rule: d/dt of the integral over t returns the series.
    h = 7.0
    back = cheb.differentiate(cheb.integrate(jnp.asarray(c), h), h)
    np.testing.assert_allclose(back[:9], c, atol=1e-13)


def test_fit_picks_the_degree_of_a_polynomial():
    tau = jnp.linspace(-1, 1, 200)
    c = np.zeros((30, 1))
    c[:8, 0] = np.random.default_rng(0).normal(size=8)
    fit = jax.jit(cheb.fit, static_argnums=(3,))
    sf = fit(tau, cheb.evaluate(jnp.asarray(c), tau), jnp.ones(200), 30)
    assert int(sf.terms) == 8 and bool(sf.converged)
    np.testing.assert_allclose(sf.coef, c, atol=1e-13)


@pytest.mark.slow  # 40 s on 2 loaded cores
def test_transforms(chain):
    model, rec, _, _ = chain
    base = jv.measure(rec, quantities=("a", "f"))
    ident = jv.Chebyshev(degree=60)
    ref = jv.StateSpaceModel.from_structural(model)

    def minvk(a):
        r = jv.TimeRecord(t=base.t, a=a, f=base.f, B=base.B)
        return jv.identify(r, ident, throw=False).model.MinvK

    K = jax.jit(minvk)(base.a)
    assert rel_err(K, ref.MinvK) <= SERIES_RTOL
    # vmap over two records (the same accelerations, scaled with their forces), with the
    # automatic degree: the choice is made by masks inside the trace.
    scales = jnp.array([1.0, 2.0])

    def batch(s):
        r = jv.TimeRecord(t=base.t, a=s * base.a, f=s * base.f, B=base.B)
        sol = jv.identify(r, jv.Chebyshev(), throw=False)
        return sol.model.MinvK, sol.initial_conditions[1], sol.stats["degree"]

    Ks, v0s, degs = jax.vmap(batch)(scales)
    assert int(degs[0]) == int(degs[1])
    assert rel_err(Ks[1], ref.MinvK) <= SERIES_RTOL
    np.testing.assert_allclose(v0s[1], 2 * v0s[0], rtol=1e-8)
    # grad of trace(M^-1 K) w.r.t. a perturbation of the accelerations, against central
    # finite differences (small steps: the single-force regression has condition ~1e7).
    d = jnp.asarray(np.random.default_rng(5).normal(size=base.a.shape)) * 1e-3
    g = jax.jit(lambda e: jnp.trace(minvk(base.a + e * d)))
    grad = float(jax.grad(g)(0.0))
    fd = float((g(1e-6) - g(-1e-6)) / 2e-6)
    assert abs(grad - fd) <= 1e-3 * abs(fd)


def test_structural_errors(chain):
    _, rec, _, _ = chain
    acc = jv.measure(rec, quantities=("a", "f"))
    with pytest.raises(ValueError, match="quantity"):
        jv.Chebyshev(quantity="jerk")
    with pytest.raises(ValueError, match="needs `v`"):
        jv.identify(acc, jv.Chebyshev(quantity="v"))
    with pytest.raises(ValueError, match="fewer terms than samples"):
        jv.identify(acc, jv.Chebyshev(degree=5000))
    with pytest.raises(TypeError, match="one TimeRecord"):
        jv.identify([acc, acc], jv.Chebyshev())
