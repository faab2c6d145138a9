"""Identified models to and from python-control and scipy.signal."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxvib as jv
from helpers import EIGHT_DIGITS, rel_err, simulate_zoh

ct = pytest.importorskip("control")
signal = pytest.importorskip("scipy.signal")

TRUTH = jv.systems.spring_mass_chain()  # 8 DOF, 8 forces


@pytest.fixture(scope="module")
def identified():
    """M, C, K and M^-1 K, M^-1 C, D1 identified from a noise-free record."""
    rng = np.random.default_rng(0)
    exc = jv.BangBang(jnp.ones(8), np.linspace(0.2, 1.3, 8), rng.uniform(0, 2 * np.pi, 8))
    rec = simulate_zoh(TRUTH, exc, jnp.linspace(0.0, 100.0, 1001))
    return (
        jv.identify(rec, jv.ConfigurationSpace()).model,
        jv.identify(rec, jv.StateSpace()).model,
    )


@pytest.fixture(scope="module")
def test_input():
    """A held random force on a uniform grid, and the record jaxvib simulates for it."""
    rng = np.random.default_rng(1)
    ts = np.linspace(0.0, 30.0, 301)
    u = rng.normal(size=(ts.size, 8))
    return ts, jv.Sampled(ts, u, interpolation="zoh")


def test_discrete_control_response_equals_jaxvib_simulation(identified, test_input):
    """identified model -> python-control (ZOH-sampled) -> forced_response == simulate."""
    model = identified[0]
    assert rel_err(model.K, TRUTH.K) < EIGHT_DIGITS
    ts, exc = test_input
    rec = simulate_zoh(model, exc, ts)
    sys = jv.to_control(model, outputs=("x", "v", "a"), dt=ts[1] - ts[0])
    assert sys.isdtime(strict=True) and sys.ninputs == 8 and sys.noutputs == 24
    resp = ct.forced_response(sys, T=ts, U=np.asarray(rec.f).T, X0=np.zeros(16))
    y = resp.outputs.T
    want = np.hstack([np.asarray(rec.x), np.asarray(rec.v), np.asarray(rec.a)])
    assert np.max(np.abs(y - want)) <= 1e-10 * np.max(np.abs(want))
    assert sys.output_labels[:2] == ["x1", "x2"] and sys.input_labels[0] == "f1"


def test_state_space_model_to_scipy_dlsim_equals_jaxvib(identified, test_input):
    ss_model = identified[1]
    ts, exc = test_input
    rec = simulate_zoh(TRUTH, exc, ts)
    dsys = jv.to_scipy(ss_model, outputs=("x", "a"), dt=ts[1] - ts[0])
    _, y, _ = signal.dlsim(dsys, np.asarray(rec.f), t=ts)
    want = np.hstack([np.asarray(rec.x), np.asarray(rec.a)])
    assert np.max(np.abs(y - want)) <= 1e-7 * np.max(np.abs(want))  # identified to ~1e-9


def test_continuous_systems_have_the_model_eigenvalues(identified):
    model = identified[0]
    lam = np.sort_complex(np.asarray(model.eigenvalues()))
    poles = jv.to_control(model).poles()
    np.testing.assert_allclose(np.sort_complex(poles), lam, rtol=1e-10)
    eigs = np.linalg.eigvals(jv.to_scipy(model).A)  # scipy's poles go through a polynomial
    np.testing.assert_allclose(np.sort_complex(eigs), lam, rtol=1e-10)
    # the continuous response to a step is python-control's own matrix-exponential solution
    sys = jv.to_control(TRUTH, outputs="x")
    T = np.linspace(0.0, 10.0, 101)
    U = np.zeros((8, T.size))
    U[3] = 1.0
    y = ct.forced_response(sys, T=T, U=U).outputs.T
    rec = simulate_zoh(TRUTH, jv.Sampled(T, U.T, interpolation="zoh"), T)
    assert np.max(np.abs(y - np.asarray(rec.x))) <= 1e-10 * np.max(np.abs(y))


@pytest.mark.parametrize("discrete", [False, True])
def test_from_control_recovers_the_model(identified, discrete):
    model = identified[1]
    sys = jv.to_control(model, outputs=("x", "a"), dt=0.05 if discrete else None)
    back = jv.from_control(sys)
    for nm in ("MinvK", "MinvC", "D1"):
        assert rel_err(getattr(back, nm), getattr(model, nm)) < 1e-9, nm


@pytest.mark.parametrize("dt", [None, 0.05])
def test_from_scipy_system_recovers_the_model(identified, dt):
    model = identified[1]
    back = jv.from_control(jv.to_scipy(model, outputs=("x", "v"), dt=dt))
    for nm in ("MinvK", "MinvC", "D1"):
        assert rel_err(getattr(back, nm), getattr(model, nm)) < 1e-9, nm


def test_from_control_accepts_any_realization_with_displacement_outputs():
    ref = jv.StateSpaceModel.from_structural(TRUTH)
    A, B, C, D = (np.asarray(getattr(jv.to_scipy(TRUTH), k)) for k in "ABCD")
    T = np.random.default_rng(2).normal(size=(16, 16)) + 4 * np.eye(16)
    Ti = np.linalg.inv(T)
    other = ct.ss(T @ A @ Ti, T @ B, C @ Ti, D)
    back = jv.from_control(other)
    for nm in ("MinvK", "MinvC", "D1"):
        assert rel_err(getattr(back, nm), getattr(ref, nm)) < 1e-9, nm


def test_from_control_refuses_non_mechanical_systems():
    with pytest.raises(ValueError, match="even number of states"):
        jv.from_control(ct.ss(np.eye(3), np.ones((3, 1)), np.ones((1, 3)), 0))
    acc = jv.to_control(TRUTH, outputs="a")  # C B = D1 != 0: not displacements
    with pytest.raises(ValueError, match="C B is not zero"):
        jv.from_control(acc)
    with pytest.raises(ValueError, match="`outputs` must name"):
        jv.to_control(TRUTH, outputs=("q",))
