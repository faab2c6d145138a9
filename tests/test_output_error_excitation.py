"""OutputError with a continuous excitation (`excitation=`, `simulator=Diffrax()`): the
model response by diffrax, so a swept sine or a multisine is modelled exactly where the
zero-order-hold recursion of the sampled force is off by O(dt); its forward-mode Jacobian
through the solve against finite differences; jit/vmap with throw=False; clear errors.

Small problems (a 3-mass chain, 300 samples) and shared shapes: most of the time here is
the compilation of the diffrax solves."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvib as jv
from helpers import EIGHT_DIGITS, rel_err
from jaxvib._identify.output_error import _block_scale, _Problem, _state_scale

M_ = 300
DT = 0.05


def _chain():
    return jv.parametrised_chain(
        3, m=[1.0, 1.5, 0.8], k=[40.0, 30.0, 25.0], c=[0.3, 0.8, 0.2], B=np.eye(3)[:, 2:]
    )


def _sweep(amplitude=1.0):
    # Through the chain's three modes (about 2.4 to 9 rad/s) in 15 s.
    return jv.SweptSine(amplitude, 1.0, 12.0, M_ * DT)


def _multisine():
    w = jnp.array([1.3, 2.9, 4.4, 6.1, 8.3, 10.7])
    return jv.Multisine(jnp.ones(6), w, jnp.arange(6.0) ** 2 * np.pi / 6)


def _ts():
    return jnp.arange(M_) * DT


@pytest.fixture(scope="module")
def sweep_record():
    """Exact accelerations at every DOF from rest under the sweep, by diffrax."""
    full = jv.simulate(_chain().model(), _sweep(), _ts(), simulator=jv.Diffrax())
    return jv.TimeRecord(t=full.t, a=full.a, f=full.f, B=full.B)


def _eig_err(model, truth):
    got, want = np.asarray(model.eigenvalues()), np.asarray(truth.eigenvalues())
    return float(np.max(np.abs(got - want) / np.abs(want)))


def test_swept_sine_exact_where_zero_order_hold_is_biased(sweep_record):
    truth = jv.StateSpaceModel.from_structural(_chain().model())
    start = jv.StateSpaceModel(truth.MinvK * 1.1, truth.MinvC * 0.9, truth.D1 * 1.1)
    sol = jv.identify(sweep_record, jv.OutputError(initial=start, excitation=_sweep()))
    assert sol.result == jv.RESULTS.successful
    assert rel_err(sol.model.MinvK, truth.MinvK) < EIGHT_DIGITS
    assert rel_err(sol.model.MinvC, truth.MinvC) < EIGHT_DIGITS
    assert _eig_err(sol.model, truth) < EIGHT_DIGITS
    # The statistics and the uncertainty are those of the sampled-force fit.
    assert set(jv.OutputError.stats_keys) <= set(sol.stats)
    assert np.all(np.isfinite(np.asarray(sol.uncertainty.frequency_std)))
    assert int(sol.stats["rank"]) == int(sol.stats["unknowns"])
    # The same record and start through the zero-order hold of the sampled force: the
    # O(dt) model error biases the estimate far beyond round-off.
    zoh = jv.identify(sweep_record, jv.OutputError(initial=start), throw=False)
    assert rel_err(zoh.model.MinvK, truth.MinvK) > 1e-5
    assert _eig_err(zoh.model, truth) > 1e-5


def test_fewer_sensors_than_dofs_parametrised_force_not_recorded():
    # Springs and dashpots of the chain from the accelerations of masses 2 and 3 under a
    # multisine at the tip; the record holds no force (f=None): the excitation is the force.
    pm = _chain().with_free(["k1", "k2", "k3", "c1", "c2", "c3"])
    exc = _multisine()
    full = jv.simulate(pm.model(), exc, _ts(), simulator=jv.Diffrax())
    rec = jv.TimeRecord(t=full.t, a=full.a[:, 1:], B=np.asarray(pm.model().B)[1:])
    start = np.asarray(pm.theta)[pm.free_index] * (1 + 0.1 * np.cos(np.arange(6)))
    sol = jv.identify(rec, jv.OutputError(structure=pm, dofs=(1, 2), initial=start, excitation=exc))
    assert sol.result == jv.RESULTS.successful
    assert rel_err(sol.uncertainty.theta, np.asarray(pm.theta)[pm.free_index]) < EIGHT_DIGITS
    assert rel_err(sol.model.K, pm.model().K) < EIGHT_DIGITS
    assert _eig_err(sol.model, pm.model()) < EIGHT_DIGITS


def test_diffrax_jacobian_matches_finite_differences(sweep_record):
    oe = jv.OutputError(initial=_chain().model(), excitation=_sweep())
    rec = sweep_record
    S, sensors, quantities = oe._setup([rec])
    d = oe._data([rec], quantities, S.r)
    theta0 = S.pack(oe.initial)
    scale = jnp.concatenate([_block_scale(S, theta0), _state_scale(S, sensors, theta0, d)])
    prob = _Problem(S, sensors, d, scale, True, 10, jv.Diffrax())
    z0 = jnp.concatenate([S.to_unknowns(theta0), jnp.zeros(2 * S.n)]) / scale
    z = z0 * (1 + 0.05 * jnp.sin(jnp.arange(z0.size))) + 0.01  # away from the optimum
    ssr, G, N = jax.jit(lambda zz: prob.linearise(zz))(z)
    # Central differences of the errors (the test oracle only), step 1e-4 of the O(1)
    # scaled unknowns: truncation ~1e-8, the integrator's tolerance noise ~1e-7 relative.
    h = 1e-4
    E0 = jax.jit(lambda zz: prob.errors(zz))(z)
    steps = h * jnp.eye(z.size)
    Ep, Em = jax.jit(jax.vmap(lambda s: (prob.errors(z + s), prob.errors(z - s))))(steps)
    J = np.moveaxis(np.asarray((Ep - Em) / (2 * h)), 0, -1)  # (m, p, Q)
    E0 = np.asarray(E0)
    np.testing.assert_allclose(np.asarray(ssr), np.sum(E0**2, axis=0), rtol=1e-12)
    Gfd = np.einsum("mp,mpq->pq", E0, J)
    Nfd = np.einsum("mpq,mps->pqs", J, J)
    for got, want in ((G, Gfd), (N, Nfd)):
        np.testing.assert_allclose(
            np.asarray(got), want, rtol=1e-5, atol=1e-6 * float(np.max(np.abs(want)))
        )


def test_vmapped_noisy_batch_default_start_no_force_record(sweep_record):
    # A small Monte Carlo batch under jax.vmap with throw=False: records without `f`, the
    # default start (Subspace on the excitation's samples), then the diffrax model.
    truth = jv.StateSpaceModel.from_structural(_chain().model())
    oe = jv.OutputError(excitation=_sweep())
    a = sweep_record.a
    noise = (
        jax.random.normal(jax.random.key(0), (2,) + a.shape)
        * (1e-4 * jnp.std(a, axis=0))[None, None, :]
    )

    def fit(e):
        rec = jv.TimeRecord(t=sweep_record.t, a=a + e, B=sweep_record.B)
        sol = jv.identify(rec, oe, throw=False)
        return sol.result._value, sol.model.MinvK, sol.uncertainty.frequency_std

    codes, MinvK, fstd = jax.jit(jax.vmap(fit))(noise)
    assert np.all(np.asarray(codes) == jv.RESULTS.successful._value)
    for k in range(2):
        assert rel_err(MinvK[k], truth.MinvK) < 1e-3
    assert np.all(np.isfinite(np.asarray(fstd)))


def test_clear_errors(sweep_record):
    rec = sweep_record
    with pytest.raises(TypeError, match="`excitation` must be a jaxvib excitation"):
        jv.OutputError(excitation=np.ones((M_, 1)))
    with pytest.raises(TypeError, match="`simulator` must be"):
        jv.OutputError(excitation=_sweep(), simulator="rk4")
    with pytest.raises(ValueError, match="`simulator=` applies to a continuous"):
        jv.OutputError(simulator=jv.Diffrax())
    # Channel count: against the record's f, and against the model's r.
    two = jv.SweptSine(jnp.ones(2), 1.0, 12.0, M_ * DT)
    with pytest.raises(ValueError, match="`excitation` has 2 channels but the record's `f`"):
        jv.identify(rec, jv.OutputError(excitation=two))
    free = jv.TimeRecord(t=rec.t, a=rec.a[:, 1:], B=np.asarray(rec.B)[1:])
    with pytest.raises(ValueError, match="`excitation` has 2 channels but the model has r = 1"):
        jv.identify(free, jv.OutputError(structure=_chain(), dofs=(1, 2), excitation=two))
    # A record's f that is not the excitation's samples.
    with pytest.raises(ValueError, match="`excitation` does not match the record's `f`"):
        jv.identify(rec, jv.OutputError(excitation=_sweep(2.0)))
    # Several records: one excitation per record.
    with pytest.raises(ValueError, match="one per record"):
        jv.identify([rec, rec], jv.OutputError(excitation=_sweep()))
    with pytest.raises(ValueError, match="one per record"):
        jv.identify([rec, rec], jv.OutputError(excitation=(_sweep(),)))


def test_cramer_rao_with_diffrax_matches_the_held_force_bound():
    # A force held over each sample interval, given as a continuous excitation (jumps at
    # the samples): diffrax integrates exactly the model the zero-order-hold recursion
    # steps, so the two bounds agree, by two independent simulations.
    pm = _chain()
    ts = _ts()[:120]
    u = jax.random.normal(jax.random.key(2), (ts.size, 1))
    exc = jv.Sampled(ts, u, interpolation="zoh")
    noise = jv.GaussianNoise(relative=0.01)
    held = jv.cramer_rao(pm.model(), exc, ts, noise=noise)
    cont = jv.cramer_rao(pm.model(), exc, ts, noise=noise, simulator=jv.Diffrax())
    F0, F1 = np.asarray(held.fisher), np.asarray(cont.fisher)
    d = np.sqrt(np.diag(F0))
    np.testing.assert_allclose(F1 / np.outer(d, d), F0 / np.outer(d, d), rtol=0, atol=1e-7)
    np.testing.assert_allclose(
        np.asarray(cont.frequency_std), np.asarray(held.frequency_std), rtol=1e-6
    )
    with pytest.raises(TypeError, match="`excitation` must be a jaxvib excitation"):
        jv.cramer_rao(pm.model(), np.asarray(u), ts, noise=noise, simulator=jv.Diffrax())


def test_zero_order_hold_option_holds_the_midpoint_values():
    # simulator=ZeroOrderHold(): the excitation held at each interval's midpoint (as
    # simulate(..., simulator=ZeroOrderHold()) records f), through the sampled-force path.
    ts = _ts()[:120]
    exc = jv.Sampled(ts, jnp.sin(0.7 * ts) + jnp.cos(3.1 * ts), interpolation="zoh")
    full = jv.simulate(_chain().model(), exc, ts, simulator=jv.ZeroOrderHold())
    rec = jv.TimeRecord(t=full.t, a=full.a, f=full.f, B=full.B)
    oe = jv.OutputError(excitation=exc, simulator=jv.ZeroOrderHold())
    oe.check_data(rec)  # agrees with the held values
    S, sensors, quantities = oe._setup([rec])
    d = oe._data([rec], quantities, S.r)
    assert d.exc is None and bool(d.agrees)
    np.testing.assert_array_equal(np.asarray(d.u[0]), np.asarray(full.f))
    smooth = jv.SweptSine(1.0, 1.0, 12.0, ts[-1])
    with pytest.raises(ValueError, match="midpoints of its intervals"):
        jv.OutputError(excitation=smooth, simulator=jv.ZeroOrderHold()).check_data(rec)
