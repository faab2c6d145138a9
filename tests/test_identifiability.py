"""The test planner `identifiability`: rank, conditioning, controllability, verdicts."""

import jax.numpy as jnp
import numpy as np

import jaxvib as jv
from helpers import rich_excitations

TS = jnp.linspace(0.0, 100.0, 1001)


def test_truss_planning():
    truss = jv.systems.plane_truss()
    five = np.eye(8)[:, :5]
    bang = jv.BangBang(jnp.ones(5), np.linspace(0.2, 0.9, 5), np.arange(5.0))
    plan = jv.identifiability(truss, bang, TS, jv.StateSpace(), B=five)
    assert plan.verdict == "identifiable" and plan.identifiable and plan.controllable
    assert plan.rank == plan.unknowns == 21
    # The planner's condition number is that of the column-scaled regressor [x v f] of the
    # noise-free response, recomputed here independently with numpy.
    model5 = jv.StructuralModel(M=truss.M, C=truss.C, K=truss.K, B=five)
    rec = jv.simulate(model5, bang, TS, simulator=jv.ZeroOrderHold())  # the planner's default
    Z = np.hstack([np.asarray(rec.x), np.asarray(rec.v), np.asarray(rec.f)])
    s = np.linalg.svd(Z / np.linalg.norm(Z, axis=0), compute_uv=False)
    np.testing.assert_allclose(plan.condition_number, s[0] / s[-1], rtol=1e-6)
    # Single-frequency sines: controllable, yet rank deficient (rigid-body motion).
    harm = jv.Harmonic(jnp.ones(5), np.linspace(0.3, 1.2, 5), np.arange(5.0))
    plan = jv.identifiability(truss, harm, TS, jv.StateSpace(), B=five)
    assert plan.verdict == "not identifiable" and plan.controllable
    assert plan.rank == plan.unknowns - 1
    assert "rigid-body" in plan.explanation and "not rich enough" in plan.explanation
    # Vertical forces only (five channels, one location twice): (A, B) is not
    # controllable, whatever the waveform.
    vertical = np.eye(8)[:, [1, 3, 5, 7, 1]]
    plan = jv.identifiability(truss, bang, TS, jv.StateSpace(), B=vertical)
    assert not plan.controllable and plan.verdict == "not identifiable"
    assert "not controllable" in plan.explanation
    assert np.all(np.abs(plan.uncontrollable_eigenvalues) < 1e-6)  # rigid-body modes


def test_configuration_space_planning_names_the_missing_forces():
    chain = jv.systems.spring_mass_chain()
    exc = rich_excitations(chain, "multisine")
    exc7 = jv.Multisine(exc.amplitudes[:7], exc.omegas, exc.phases[:7])
    plan = jv.identifiability(chain, exc7, TS, B=np.eye(8)[:, :7])
    assert plan.verdict == "not identifiable" and plan.controllable
    assert "needs n = 8 independent force channels or known_mass; 7 given" in plan.explanation
    known = jv.ConfigurationSpace(known_mass=chain.M)
    plan = jv.identifiability(chain, exc7, TS, known, B=np.eye(8)[:, :7])
    assert plan.verdict == "identifiable" and plan.rank == plan.unknowns == 16
    plan = jv.identifiability(chain, exc7, TS, known, B=np.eye(8)[:, :7], max_condition=1.0)
    assert plan.verdict == "ill-conditioned" and plan.identifiable
    assert "amplified" in plan.explanation
