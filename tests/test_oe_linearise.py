"""OutputError's structured sensitivity recursion (`_Problem.linearise`) against JAX's
forward-mode Jacobian of the simulated errors (`linearise_reference`), in the solver's
coordinates: log coordinates of positive physical parameters with fewer sensors than
DOFs. The state-space and structural unknowns (and `initial_state="zero"`, two records,
dropouts) are checked the same way by
test_output_error.py::test_structured_sensitivities_match_forward_mode_jacobian, which
also covered this file's former state-space case (all DOFs, one record): folded there."""

import jax
import jax.numpy as jnp
import numpy as np

import jaxvib as jv
from jaxvib._identify.output_error import _block_scale, _Problem, _state_scale


def _record(model, dofs, dt, m, key):
    ts = jnp.arange(m) * dt
    u = jax.random.normal(jax.random.key(key), (m, model.r))
    full = jv.simulate(
        model, jv.Sampled(ts, u, interpolation="zoh"), ts, simulator=jv.ZeroOrderHold()
    )
    idx = list(dofs)
    return jv.TimeRecord(
        t=full.t,
        a=full.a[:, idx] + 0.01 * jnp.cos(full.t)[:, None],
        f=full.f,
        B=np.asarray(model.B)[idx],
    )


def _problem(oe, rec):
    S, sensors, quantities = oe._setup([rec])
    d = oe._data([rec], quantities, S.r)
    theta0 = S.pack(oe.initial) if oe.initial is not None else S.pack(oe.structure)
    scale_t = _block_scale(S, theta0)
    g_scale = _state_scale(S, sensors, theta0, d)
    scale = jnp.concatenate([scale_t, g_scale])
    z0 = jnp.concatenate([S.to_unknowns(theta0), jnp.zeros(2 * S.n)]) / scale
    return _Problem(S, sensors, d, scale, True, 10), z0


def test_structured_linearisation_matches_forward_mode_jacobian():
    pm = jv.parametrised_chain(
        3, m=[1.0, 1.5, 0.8], k=[40.0, 30.0, 25.0], c=[0.3, 0.8, 0.2], B=np.eye(3)[:, 2:]
    )
    pm = pm.with_free(["k1", "k2", "k3", "c1", "c2", "c3"])
    rec = _record(pm.model(), (1, 2), 0.05, 120, key=1)
    oe = jv.OutputError(structure=pm, dofs=(1, 2))
    prob, z0 = _problem(oe, rec)
    z = z0 * (1 + 0.05 * jnp.sin(jnp.arange(z0.size)))  # away from the start
    got = jax.jit(lambda zz: prob.linearise(zz))(z)
    want = jax.jit(lambda zz: prob.linearise_reference(zz))(z)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(
            np.asarray(g), np.asarray(w), rtol=1e-8, atol=1e-10 * float(jnp.max(jnp.abs(w)))
        )
