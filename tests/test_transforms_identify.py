"""`identify` under jax.jit, jax.vmap and jax.grad (gradients against finite differences)."""

import jax
import jax.numpy as jnp
import numpy as np

import jaxvib as jv
from helpers import EIGHT_DIGITS, matrix_errors, simulate_zoh, state_space_errors

TS = jnp.linspace(0.0, 40.0, 401)
MODEL = jv.systems.example2()
OMEGAS = jnp.array([0.3, 1.1, 2.9])
PHASES = jnp.array([[0.0, 1.0, 2.0], [0.5, 2.5, 4.0]])


def _record(scale=1.0, seed=0):
    amps = jax.random.normal(jax.random.key(seed), (2, 3)) * scale
    return simulate_zoh(MODEL, jv.Multisine(amps, OMEGAS, PHASES), TS)


def test_jit_matches_eager():
    rec = _record()
    eager = jv.identify(rec, jv.ConfigurationSpace())
    jitted = jax.jit(lambda r: jv.identify(r, jv.ConfigurationSpace()))(rec)
    np.testing.assert_allclose(jitted.model.K, eager.model.K, rtol=1e-12)
    assert max(matrix_errors(jitted.model, MODEL).values()) <= EIGHT_DIGITS


def test_vmap_over_batch_of_records():
    recs = [_record(seed=s) for s in range(3)]
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *recs)
    sols = jax.jit(jax.vmap(lambda r: jv.identify(r, jv.StateSpace(), throw=False)))(batch)
    assert sols.model.MinvK.shape == (3, 2, 2)
    for i in range(3):
        model = jax.tree.map(lambda x, i=i: x[i], sols.model)
        assert max(state_space_errors(model, MODEL).values()) <= EIGHT_DIGITS
    assert np.all(np.asarray(sols.result == jv.RESULTS.successful))


def _fd(fun, x, h):
    return (fun(x + h) - fun(x - h)) / (2 * h)


def test_grad_wrt_data_matches_finite_differences():
    rec = _record()
    direction = jax.random.normal(jax.random.key(7), rec.x.shape) * jnp.std(rec.x)

    def k11(eps):
        r = jv.TimeRecord(rec.t, rec.x + eps * direction, rec.v, rec.a, rec.f, rec.B)
        return jv.identify(r, jv.ConfigurationSpace(), throw=False).model.K[0, 0]

    g = jax.grad(k11)(0.0)
    fd = _fd(jax.jit(k11), 0.0, 1e-5)
    assert abs(float(g)) > 1e-3
    np.testing.assert_allclose(g, fd, rtol=1e-6)


def test_grad_wrt_excitation_parameter_through_simulate():
    # With a fixed noise realisation the estimate depends on the excitation amplitude
    # (signal-to-noise ratio): d K11 / d scale through simulate and identify.
    noise = 1e-3 * jax.random.normal(jax.random.key(3), (TS.shape[0], 2))

    def k11(scale):
        rec = _record(scale)
        noisy = jv.TimeRecord(rec.t, rec.x + noise, rec.v, rec.a, rec.f, rec.B)
        return jv.identify(noisy, jv.ConfigurationSpace(), throw=False).model.K[0, 0]

    g = jax.grad(k11)(1.0)
    fd = _fd(jax.jit(k11), 1.0, 1e-5)
    assert abs(float(g)) > 1e-4
    np.testing.assert_allclose(g, fd, rtol=1e-5)
