"""simulate, steady_state and frequency_response against exact and independent solutions.

Oracles: the closed-form harmonic response (steady state from the complex frequency
response plus the homogeneous part from scipy's matrix exponential), the exact solution for
piecewise-constant forcing (scipy expm between every sample and switching instant), and
scipy's DOP853 at tight tolerance. Two structures: the spring-mass chain (proportional
damping) and the plane truss (non-proportional damping, three rigid-body modes).
"""

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate as si

import jaxvib as jv
from helpers import exact_piecewise_constant, harmonic_closed_form

# "Exact" means the integrator's tolerance (rtol 1e-11), accumulated over ~40 cycles.
SIM_EXACT = 1e-9

TS = np.linspace(0.0, 200.0, 2001)  # 2001 samples, dt = 0.1 s (shared shape: one compile)
# One static step budget for the harmonic tests, so they share one compilation.
HARMONIC_SIM = jv.Diffrax(max_steps=2**16)
MODELS = {
    "chain": jv.systems.spring_mass_chain,
    "truss": jv.systems.plane_truss,  # non-proportional damping, rigid-body modes
}


def max_rel(a, b) -> float:
    """max |a - b| / max |b| over the whole record."""
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def initial_state(n, seed):
    rng = np.random.default_rng(seed)
    return 0.1 * rng.normal(size=n), 0.1 * rng.normal(size=n)


def acceleration(model, x, v, f):
    M, C, K, B = (np.asarray(getattr(model, q)) for q in "MCKB")
    return np.linalg.solve(M, (f @ B.T - v @ C.T - x @ K.T).T).T


@pytest.mark.parametrize("name", list(MODELS))
def test_harmonic_matches_closed_form(name):
    model = MODELS[name]()
    n = model.n
    rng = np.random.default_rng(1)
    amps, phases = rng.uniform(0.5, 1.5, n), rng.uniform(0, 2 * np.pi, n)
    omega = 0.63  # between natural frequencies of both structures
    x0, v0 = initial_state(n, 2)
    rec = jv.simulate(
        model, jv.Harmonic(amps, omega, phases), TS, x0=x0, v0=v0, simulator=HARMONIC_SIM
    )
    x_ref, v_ref = harmonic_closed_form(model, amps, omega, phases, TS, x0, v0)
    f_ref = amps[None, :] * np.sin(omega * TS[:, None] + phases[None, :])
    assert max_rel(rec.x, x_ref) <= SIM_EXACT
    assert max_rel(rec.v, v_ref) <= SIM_EXACT
    assert max_rel(rec.f, f_ref) <= 1e-13
    # Acceleration from the equation of motion, not differencing.
    assert max_rel(rec.a, acceleration(model, x_ref, v_ref, f_ref)) <= SIM_EXACT
    assert rec.t.shape == (2001,) and rec.x.shape == (2001, n)
    np.testing.assert_array_equal(rec.B, model.B)


# Bang-bang with omega = pi/2 switches every 2 s = 20 samples; phases shifted by whole
# samples keep every switch on a sample instant. The off-sample case keeps the same
# largest omega (so the same number of switching instants: one compilation).
def _bang_on_samples(n, rng):
    omega = np.full(n, np.pi / 2)
    return jv.BangBang(rng.uniform(0.5, 1.5, n), omega, -omega * 0.1 * rng.integers(0, 20, n))


def _bang_off_samples(n, rng):
    omega = np.concatenate([[np.pi / 2], rng.uniform(0.2, 1.2, n - 1)])
    return jv.BangBang(rng.uniform(0.5, 1.5, n), omega, rng.uniform(0, 2 * np.pi, n))


@pytest.mark.parametrize("name", list(MODELS))
def test_bang_bang_on_samples_matches_zero_order_hold(name):
    model = MODELS[name]()
    rng = np.random.default_rng(3)
    exc = _bang_on_samples(model.n, rng)
    x0, v0 = initial_state(model.n, 4)
    rec = jv.simulate(model, exc, TS, x0=x0, v0=v0)
    zoh = jv.simulate(model, exc, TS, x0=x0, v0=v0, simulator=jv.ZeroOrderHold())
    assert max_rel(rec.x, zoh.x) <= SIM_EXACT
    assert max_rel(rec.v, zoh.v) <= SIM_EXACT
    # The held force is the value after the switch: the sampled force away from switches.
    jumps = np.asarray(exc.jump_times(TS[0], TS[-1]))
    assert np.all(np.isin(jumps[jumps <= TS[-1]].round(9), TS.round(9)))


@pytest.mark.parametrize("name", list(MODELS))
def test_bang_bang_off_samples_matches_exact_piecewise(name):
    model = MODELS[name]()
    rng = np.random.default_rng(5)
    exc = _bang_off_samples(model.n, rng)
    x0, v0 = initial_state(model.n, 6)
    jumps = exc.jump_times(TS[0], TS[-1])
    inside = np.asarray(jumps)[(jumps > TS[0]) & (jumps < TS[-1])]
    assert inside.size > 100 and not np.any(np.isin(inside.round(9), TS.round(9)))
    rec = jv.simulate(model, exc, TS, x0=x0, v0=v0)
    x_ref, v_ref = exact_piecewise_constant(model, exc, TS, x0, v0, jumps)
    assert max_rel(rec.x, x_ref) <= SIM_EXACT
    assert max_rel(rec.v, v_ref) <= SIM_EXACT
    # Stepping over the switches without telling the solver would be far less accurate:
    # the zero-order hold (force frozen per sample interval) misses them by O(dt).
    zoh = jv.simulate(model, exc, TS, x0=x0, v0=v0, simulator=jv.ZeroOrderHold())
    assert max_rel(zoh.x, x_ref) > 1e-4


@pytest.mark.parametrize("name", list(MODELS))
def test_swept_sine_matches_dop853(name):
    model = MODELS[name]()
    n = model.n
    ts = np.linspace(0.0, 100.0, 501)
    rng = np.random.default_rng(7)
    exc = jv.SweptSine(
        rng.uniform(0.5, 1.5, n), 0.05, rng.uniform(1.0, 1.4, n), 100.0, rng.uniform(0, 6, n)
    )
    x0, v0 = initial_state(n, 8)
    rec = jv.simulate(model, exc, ts, x0=x0, v0=v0)
    M, C, K, B = (np.asarray(getattr(model, q)) for q in "MCKB")
    a0, w0, w1 = (np.asarray(q) for q in (exc.amplitudes, exc.omega0, exc.omega1))
    ph = np.asarray(exc.phases)

    def rhs(t, y):
        f = a0 * np.sin(w0 * t + 0.5 * (w1 - w0) / 100.0 * t**2 + ph)
        return np.concatenate([y[n:], np.linalg.solve(M, B @ f - C @ y[n:] - K @ y[:n])])

    ref = si.solve_ivp(
        rhs,
        (0.0, 100.0),
        np.concatenate([x0, v0]),
        method="DOP853",
        t_eval=ts,
        rtol=1e-13,
        atol=1e-300,
    )
    assert ref.success
    assert max_rel(rec.x, ref.y[:n].T) <= SIM_EXACT
    assert max_rel(rec.v, ref.y[n:].T) <= SIM_EXACT


def test_steady_state_matches_decayed_transient():
    # Heavily and non-proportionally damped chain (unequal dashpots): the slowest transient
    # decays like exp(-0.107 t), so after 170 s it is below 1e-8 of the response.
    model = jv.systems.spring_mass_chain(k=900.0, c=np.linspace(400.0, 1200.0, 8))
    assert float(np.min(-np.asarray(model.eigenvalues()).real)) > 0.1
    n = model.n
    rng = np.random.default_rng(9)
    amps, phases, omega = rng.uniform(0.5, 1.5, n), rng.uniform(0, 2 * np.pi, n), 0.7
    rec = jv.simulate(model, jv.Harmonic(amps, omega, phases), TS, simulator=HARMONIC_SIM)
    # a sin(wt + phi) = (a cos phi) sin wt + (a sin phi) cos wt.
    S, Cc = (amps * np.cos(phases))[None, :], (amps * np.sin(phases))[None, :]
    tail = TS >= 170.0
    basis = np.stack([np.sin(omega * TS[tail]), np.cos(omega * TS[tail])], axis=1)
    for quantity, data in (("x", rec.x), ("a", rec.a)):
        ss = jv.steady_state(model, jnp.array([omega]), S, Cc, quantity=quantity)
        coef, *_ = np.linalg.lstsq(basis, np.asarray(data)[tail], rcond=None)
        ref = np.concatenate([coef[0], coef[1]])
        got = np.concatenate([ss.response_sin[0], ss.response_cos[0]])
        assert np.max(np.abs(got - ref)) / np.max(np.abs(ref)) <= 1e-6, quantity
        assert ss.quantity == quantity
        np.testing.assert_array_equal(ss.force_sin, S)


def test_frequency_response_is_the_dynamic_stiffness_inverse():
    model = jv.systems.plane_truss()
    M, C, K, B = (np.asarray(getattr(model, q)) for q in "MCKB")
    omegas = np.array([0.3, 0.8485, 1.5])
    H = np.asarray(jv.frequency_response(model, omegas))
    assert H.shape == (3, 8, 8)
    for w, Hk in zip(omegas, H, strict=True):
        np.testing.assert_allclose((K - w**2 * M + 1j * w * C) @ Hk, B, atol=1e-10)


def test_steady_state_two_phases_superpose():
    # sin and cos parts are 90 degrees apart: A(S=0, C=c) equals B(S=c, C=0), B -> -A.
    model = jv.systems.example2()
    w = jnp.array([0.5, 1.0, 3.0])
    F = jnp.array([[0.1, 0.0], [0.0, 0.2], [0.3, -0.1]])
    s = jv.steady_state(model, w, F)
    c = jv.steady_state(model, w, jnp.zeros_like(F), F)
    np.testing.assert_allclose(c.response_sin, -s.response_cos, rtol=1e-13, atol=1e-16)
    np.testing.assert_allclose(c.response_cos, s.response_sin, rtol=1e-13, atol=1e-16)


def test_impulse_is_an_initial_velocity():
    # "An impulsive force on the second mass": the free response from v0 = M^-1 B J.
    # (The chain's shapes, so the zero-order-hold compilation is shared.)
    model = jv.systems.spring_mass_chain()
    J = np.zeros(8)
    J[1] = 1.0
    rec = jv.simulate(model, jv.Impulse(J), TS, simulator=jv.ZeroOrderHold())
    np.testing.assert_array_equal(rec.f, np.zeros((2001, 8)))
    x_ref, v_ref = exact_piecewise_constant(
        model, jv.Impulse(J), TS, np.zeros(8), J / 100.0, np.array([])
    )
    assert max_rel(rec.x, x_ref) <= 1e-12
    assert max_rel(rec.v, v_ref) <= 1e-12


def test_zero_order_hold_is_exact_for_held_samples():
    # A Sampled(..., "zoh") force is piecewise constant on the grid.
    model = jv.systems.plane_truss()
    u = np.random.default_rng(10).normal(size=(2001, 8))
    exc = jv.Sampled(TS, u, interpolation="zoh")
    x0, v0 = initial_state(8, 11)
    zoh = jv.simulate(model, exc, TS, x0=x0, v0=v0, simulator=jv.ZeroOrderHold())
    x_ref, v_ref = exact_piecewise_constant(model, exc, TS, x0, v0, TS)
    assert max_rel(zoh.x, x_ref) <= 1e-11
    assert max_rel(zoh.v, v_ref) <= 1e-11
    np.testing.assert_array_equal(zoh.f, u)


def test_simulate_rejects_bad_input():
    model = jv.systems.example2()
    exc = jv.Harmonic([1.0, 0.5], 0.7)
    ts = np.linspace(0.0, 1.0, 11)
    with pytest.raises(TypeError, match="StructuralModel"):
        jv.simulate(np.eye(2), exc, ts)
    with pytest.raises(TypeError, match="excitation"):
        jv.simulate(model, lambda t: t, ts)
    with pytest.raises(ValueError, match="channels"):
        jv.simulate(model, jv.Harmonic([1.0, 0.5, 0.2], 0.7), ts)
    with pytest.raises(ValueError, match="1-dimensional"):
        jv.simulate(model, exc, ts[None, :])
    with pytest.raises(ValueError, match="strictly increasing"):
        jv.simulate(model, exc, ts[::-1])
    with pytest.raises(ValueError, match="NaN"):
        jv.simulate(model, exc, np.where(ts > 0.5, np.nan, ts))
    with pytest.raises(ValueError, match="at least 2"):
        jv.simulate(model, exc, ts[:1])
    with pytest.raises(ValueError, match=r"`x0` must have shape \(2,\)"):
        jv.simulate(model, exc, ts, x0=np.zeros(3))
    with pytest.raises(ValueError, match="`x0` contains NaN"):
        jv.simulate(model, exc, ts, x0=np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="`v0`"):
        jv.simulate(model, exc, ts, v0=np.zeros((2, 1)))
    with pytest.raises(ValueError, match="uniformly spaced"):
        jv.simulate(model, exc, ts**2, simulator=jv.ZeroOrderHold())
    with pytest.raises(ValueError, match="force_sin"):
        jv.steady_state(model, jnp.array([0.5]), jnp.ones((2, 2)))
    with pytest.raises(ValueError, match="quantity"):
        jv.steady_state(model, jnp.array([0.5]), jnp.ones((1, 2)), quantity="v")
