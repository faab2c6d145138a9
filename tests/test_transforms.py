"""The public functions under jax.jit, jax.vmap and jax.grad (gradients against central
finite differences)."""

import jax
import jax.numpy as jnp
import numpy as np

import jaxvib as jv
from helpers import exact_piecewise_constant, harmonic_closed_form

# ---------------------------------------------------------------------------------------
# simulate
# ---------------------------------------------------------------------------------------

# Example 2 (2 DOF, damped), a short record: one compilation per transform.
MODEL = jv.systems.example2()
TS = jnp.linspace(0.0, 40.0, 401)
AMPS = jnp.array([0.1, 0.05])
PHASES = jnp.array([0.3, 1.1])


def _closed_form(omega, x0, v0):
    x, _ = harmonic_closed_form(MODEL, np.asarray(AMPS), omega, np.asarray(PHASES), TS, x0, v0)
    return x


@jax.jit
def _response(omega, x0):
    return jv.simulate(MODEL, jv.Harmonic(AMPS, omega, PHASES), TS, x0=x0).x


def test_simulate_under_jit():
    x0 = jnp.array([0.01, -0.02])
    x = _response(0.7, x0)
    ref = _closed_form(0.7, np.asarray(x0), np.zeros(2))
    assert float(jnp.max(jnp.abs(x - ref)) / np.max(np.abs(ref))) <= 1e-9


def test_simulate_under_vmap_over_excitation_and_initial_conditions():
    # One batch over the excitation frequency and the initial displacement together.
    omegas = jnp.array([0.4, 0.7, 2.0])
    x0s = jnp.array([[0.0, 0.0], [0.01, 0.0], [0.0, -0.02]])
    xs = jax.vmap(_response)(omegas, x0s)
    assert xs.shape == (3, 401, 2)
    for i in range(3):
        np.testing.assert_allclose(xs[i], _response(omegas[i], x0s[i]), rtol=0, atol=1e-14)
    ref = _closed_form(2.0, np.asarray(x0s[2]), np.zeros(2))
    assert float(jnp.max(jnp.abs(xs[2] - ref)) / np.max(np.abs(ref))) <= 1e-9
    assert float(jnp.max(jnp.abs(xs[0] - xs[1]))) > 1e-3  # the batch members differ


def test_grad_of_response_wrt_excitation_frequency_matches_finite_differences():
    # A response functional: the energy of the second mass's displacement over the record.
    J = lambda w: jnp.sum(_response(w, jnp.zeros(2))[:, 1] ** 2)
    w = 0.55
    g = float(jax.grad(J)(w))
    h = 1e-5
    fd = float((J(w + h) - J(w - h)) / (2 * h))
    assert abs(g - fd) <= 1e-6 * abs(fd)
    assert abs(g) > 1.0  # not a vacuous comparison of two zeros


def test_vmap_over_bang_bang_frequency_with_max_switches():
    # Traced omega: the switching instants are traced, so BangBang needs max_switches.
    def response(omega):
        exc = jv.BangBang(AMPS, omega, PHASES, max_switches=32)
        return jv.simulate(MODEL, exc, TS).x

    omegas = jnp.array([0.3, 0.9, 2.0])
    xs = jax.jit(jax.vmap(response))(omegas)
    assert xs.shape == (3, 401, 2)
    # Against the exact solution for piecewise-constant forcing (expm between switches).
    for omega, x in zip(np.asarray(omegas), xs, strict=True):
        exc = jv.BangBang(AMPS, omega, PHASES)
        jumps = exc.jump_times(0.0, 40.0)
        ref, _ = exact_piecewise_constant(MODEL, exc, TS, np.zeros(2), np.zeros(2), jumps)
        assert float(np.max(np.abs(np.asarray(x) - ref)) / np.max(np.abs(ref))) <= 1e-9
