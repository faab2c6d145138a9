"""The identifier contract (issue 11): every identifier in helpers.IDENTIFIERS (the
built-in ones and the toy of tests/_toy_identifier.py) runs through identify, jit, vmap
with a failing member, grad, throw= and Study/monte_carlo; the registry; the CLI."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvib as jv
from _toy_identifier import RidgeConfigurationSpace
from helpers import IDENTIFIERS, exact_data, exact_full_case
from jaxvib._cli import main
from jaxvib._identify import registry

NAMES = sorted(IDENTIFIERS)
# FreeForced's Gauss-Newton modal fit compiles slowly: its jit/vmap and Study cases took
# over 30 s on two loaded cores.
SLOW = {"free-forced"}
SLOW_NAMES = [pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n for n in NAMES]


# OutputError and Subspace differentiate through eigenvectors (distinct eigenvalues):
# every registered identifier meets the whole contract.
GRAD_NAMES = NAMES
THROW_NAMES = NAMES


def _records(data):
    return list(data) if isinstance(data, tuple) else [data]


def _dead_sensors(data):
    """The same data with every response channel zero (forces kept): not identifiable."""

    def dead(rec):
        for q in ("x", "v", "a"):
            if getattr(rec, q) is not None:
                rec = eqx.tree_at(
                    lambda r, q=q: getattr(r, q), rec, jnp.zeros_like(getattr(rec, q))
                )
        return rec

    recs = [dead(r) for r in _records(data)]
    return recs[0] if len(recs) == 1 else tuple(recs)


def _rel(a, b):
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(np.asarray(b)))


def test_registry_lists_every_identifier_by_cli_name():
    reg = registry()
    assert set(reg) == set(IDENTIFIERS)
    for name, cls in reg.items():
        assert cls.cli_name == name and IDENTIFIERS[name][0] is cls
    assert reg["toy-ridge"] is RidgeConfigurationSpace


def test_registry_skips_subclasses_that_do_not_declare_their_own_name():
    class Tweaked(jv.ConfigurationSpace):
        pass

    assert Tweaked.cli_name == "configuration-space"
    assert registry()["configuration-space"] is jv.ConfigurationSpace


@pytest.mark.parametrize("name", NAMES)
def test_exact_data_identified_with_declared_stats(name):
    make, case = IDENTIFIERS[name]
    identifier, model = make(), case().model
    sol = jv.identify(exact_data(name), identifier)
    assert sol.result == jv.RESULTS.successful
    assert set(identifier.stats_keys) <= set(sol.stats)
    truth, est = identifier.truth(model), identifier.estimates(sol)
    assert truth and set(truth) == set(est)
    for k in truth:
        assert _rel(est[k], truth[k]) < 1e-7, k
    np.testing.assert_allclose(
        np.asarray(sol.model.eigenvalues()), np.asarray(model.eigenvalues()), rtol=1e-7
    )
    assert identifier.min_samples(model.n, model.r) >= 2 * model.n


@pytest.mark.parametrize("name", SLOW_NAMES)
def test_jit_and_vmap_with_a_failing_member(name):
    identifier = IDENTIFIERS[name][0]()
    good, bad = exact_data(name), _dead_sensors(exact_data(name))
    eager = jv.identify(good, identifier, throw=False)
    jitted = eqx.filter_jit(lambda d: jv.identify(d, identifier, throw=False))(good)
    both = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), good, bad)
    batch = jax.vmap(lambda d: jv.identify(d, identifier, throw=False))(both)
    ok = np.asarray(batch.result == jv.RESULTS.successful)
    assert ok.tolist() == [True, False]
    e0 = identifier.estimates(eager)
    for k, v in identifier.estimates(jitted).items():
        np.testing.assert_allclose(v, e0[k], rtol=1e-9, atol=1e-12 * np.max(np.abs(e0[k])))
    for k, v in identifier.estimates(batch).items():
        np.testing.assert_allclose(v[0], e0[k], rtol=1e-7, atol=1e-9 * np.max(np.abs(e0[k])))


@pytest.mark.parametrize("name", THROW_NAMES)
def test_throw_raises_with_an_explanation_eagerly_and_under_jit(name):
    identifier = IDENTIFIERS[name][0]()
    bad = _dead_sensors(exact_data(name))
    with pytest.raises(jv.IdentificationError):
        jv.identify(bad, identifier)
    sol = jv.identify(bad, identifier, throw=False)
    assert sol.result != jv.RESULTS.successful
    assert isinstance(identifier.explain(bad, sol), str)
    with pytest.raises(Exception, match="."):  # equinox's runtime error inside jit
        jax.block_until_ready(eqx.filter_jit(lambda d: jv.identify(d, identifier).model)(bad))


@pytest.mark.parametrize("name", GRAD_NAMES)
def test_grad_through_identification_matches_finite_differences(name):
    identifier = IDENTIFIERS[name][0]()
    data = exact_data(name)

    def loss(s):
        recs = [eqx.tree_at(lambda r: r.f, r, r.f * s) for r in _records(data)]
        d = recs[0] if len(recs) == 1 else tuple(recs)
        sol = jv.identify(d, identifier, throw=False)
        return sum(jnp.sum(v) for v in identifier.estimates(sol).values())

    # Under jit: one compiled program for the forward and backward pass (jax.grad alone
    # compiles them separately: OutputError's grad took 37 s of CPU that way, 26 s jitted).
    g = jax.jit(jax.grad(loss))(1.0)
    h = 1e-5
    fd = (loss(1.0 + h) - loss(1.0 - h)) / (2 * h)
    assert np.isfinite(g) and abs(g - fd) <= 1e-5 * max(1.0, abs(fd))


@pytest.mark.parametrize("name", SLOW_NAMES)
def test_study_and_monte_carlo(name):
    make, case_of = IDENTIFIERS[name]
    identifier, case = make(), case_of()
    study = jv.Study(
        model=case.model,
        excitation=case.excitation,
        ts=case.ts,
        noise=jv.GaussianNoise(relative=1e-7, on=case.noise_on),
        identifier=identifier,
        simulator=case.simulator,
    )
    res = jv.monte_carlo(study, trials=4, key=jax.random.key(0), chunk_size=4, progress=False)
    assert res.method == ("wishart" if identifier.gram_sufficient else "explicit")
    assert set(res.errors) == set(identifier.truth(case.model))
    assert set(res.result_names()) == {"successful"}
    for k, e in res.errors.items():
        assert np.all(e < 1e-3), (k, e)


def test_min_samples_counts_unknowns_per_sample():
    n, r = 3, 2
    assert jv.ConfigurationSpace().min_samples(n, r) == 9
    assert jv.ConfigurationSpace(known_mass=jnp.eye(3)).min_samples(n, r) == 6
    assert jv.ConfigurationSpace(symmetric=True).min_samples(n, r) == 6  # 3 * 6 / 3
    assert jv.StateSpace().min_samples(n, r) == 8


def test_toy_identifier_through_the_cli(tmp_path, capsys):
    path = tmp_path / "rec.npz"
    jv.save_record(path, exact_data("toy-ridge"))
    assert main(["identify", str(path), "--method", "toy-ridge"]) == 0
    out = capsys.readouterr().out
    assert "K =" in out and "natural frequencies" in out
    rc = main(["identify", str(path), "--method", "toy-ridge", "--symmetric"])
    assert rc == 2 and "--symmetric applies only" in capsys.readouterr().err


def test_free_forced_through_the_cli(tmp_path, capsys):
    free, forced = exact_data("free-forced")
    jv.save_record(tmp_path / "free.npz", free)
    jv.save_record(tmp_path / "forced.npz", forced)
    rc = main(
        [
            "identify",
            str(tmp_path / "free.npz"),
            "--forced",
            str(tmp_path / "forced.npz"),
            "--method",
            "free-forced",
            "--json",
            str(tmp_path / "o.json"),
        ]
    )
    assert rc == 0
    import json

    res = json.loads((tmp_path / "o.json").read_text())
    K = np.array(res["matrices"]["K"])
    assert _rel(K, exact_full_case().model.K) < 1e-7
