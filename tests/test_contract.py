"""The identifier contract (issue 11): the registry, the declared stats keys, truth and
estimates, and the Study reading the contract instead of type switches."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvib as jv
from helpers import IDENTIFIERS, SMOOTH_EXCITATION, SMOOTH_TS
from jaxvib._identify import registry

MODEL = jv.systems.spring_mass_chain(2)


def test_registry_lists_every_builtin_identifier_by_cli_name():
    reg = registry()
    assert reg == {
        "chebyshev": jv.Chebyshev,
        "configuration-space": jv.ConfigurationSpace,
        "free-forced": jv.FreeForced,
        "state-space": jv.StateSpace,
        "subspace": jv.Subspace,
    }
    for name, cls in reg.items():
        assert cls.cli_name == name


def test_registry_skips_subclasses_that_do_not_declare_their_own_name():
    class Tweaked(jv.ConfigurationSpace):
        pass

    assert Tweaked.cli_name == "configuration-space"
    assert registry()["configuration-space"] is jv.ConfigurationSpace


def test_every_registered_identifier_is_in_the_test_registry():
    assert set(IDENTIFIERS) == set(registry())


@pytest.mark.parametrize("name", sorted(IDENTIFIERS))
def test_contract_holds_on_exact_data(name):
    make, exact = IDENTIFIERS[name]
    identifier = make()
    model, data = exact()
    sol = jv.identify(data, identifier)
    assert set(identifier.stats_keys) <= set(sol.stats)
    truth, est = identifier.truth(model), identifier.estimates(sol)
    assert truth and set(truth) == set(est)
    for k in truth:
        err = np.linalg.norm(est[k] - truth[k]) / np.linalg.norm(truth[k])
        assert err < 1e-6, (k, err)
    lam = np.asarray(sol.model.eigenvalues())
    np.testing.assert_allclose(lam, np.asarray(model.eigenvalues()), rtol=1e-6)
    assert identifier.min_samples(model.n, model.r) >= 2 * model.n


def test_min_samples_counts_unknowns_per_sample():
    n, r = 3, 2
    assert jv.ConfigurationSpace().min_samples(n, r) == 9
    assert jv.ConfigurationSpace(known_mass=jnp.eye(3)).min_samples(n, r) == 6
    assert jv.ConfigurationSpace(symmetric=True).min_samples(n, r) == 6  # 3 * 6 / 3
    assert jv.StateSpace().min_samples(n, r) == 8


def test_chebyshev_study_runs_and_compares_state_space_quantities():
    # Was: AttributeError 'StateSpaceModel' has no 'C' (the study assumed M, C, K).
    study = jv.Study(
        model=MODEL,
        excitation=SMOOTH_EXCITATION,
        ts=SMOOTH_TS,
        noise=jv.GaussianNoise(relative=1e-6, on=("a",)),
        identifier=jv.Chebyshev(),
    )
    res = jv.monte_carlo(study, trials=4, key=jax.random.key(0), progress=False)
    assert res.method == "explicit"
    assert set(res.errors) == {"MinvK", "MinvC", "D1"}
    assert np.all(res.result == jv.RESULTS.successful._value)
    assert np.all(res.errors["MinvK"] < 1e-3)
