"""Bias-compensated least squares (`noise=`), its noise-level estimate, its covariance, and
the exact Monte Carlo paths for it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvib as jv
from helpers import EIGHT_DIGITS, matrix_errors, state_space_errors

SUCCESS = jv.RESULTS.successful


def _chain():
    # 3 masses of 1 kg, springs 100 N/m, unequal dashpots: modal damping 1-7 %.
    return jv.systems.spring_mass_chain(3, m=1.0, k=100.0, c=np.array([1.2, 0.5, 1.0]))


def _excitation(r=3, seed=0):
    rng = np.random.default_rng(seed)
    return jv.Multisine(
        jnp.ones((r, 6)), jnp.linspace(2.0, 20.0, 6), jnp.asarray(rng.uniform(0, 6.28, (r, 6)))
    )


TS = jnp.arange(600) * 0.05


@pytest.fixture(scope="module")
def chain_record():
    model = _chain()
    return model, jv.simulate(model, _excitation(), TS, simulator=jv.ZeroOrderHold())


def _code(sol) -> int:
    return int(sol.result._value)


@pytest.mark.parametrize(
    "identifier",
    [
        jv.ConfigurationSpace(noise=jv.EstimatedNoise()),
        jv.StateSpace(noise=jv.EstimatedNoise()),
        jv.ConfigurationSpace(symmetric=True, noise=jv.EstimatedNoise()),
    ],
    ids=["cs", "ss", "cs-symmetric"],
)
def test_exact_data_unchanged(chain_record, identifier):
    # On exact data the estimated level is ~0 and the compensated fit is the plain one.
    model, rec = chain_record
    sol = jv.identify(rec, identifier)
    errs = (
        state_space_errors(sol.model, model)
        if isinstance(identifier, jv.StateSpace)
        else (matrix_errors(sol.model, model))
    )
    assert max(errs.values()) <= EIGHT_DIGITS
    assert float(sol.stats["noise_level"]) < 1e-7
    assert not bool(sol.uncertainty.biased)


@pytest.mark.parametrize("rel", [0.01, 0.03])
def test_estimated_level(chain_record, rel):
    model, rec = chain_record
    noisy = jv.GaussianNoise(relative=rel)(rec, key=jax.random.key(3))
    sol = jv.identify(noisy, jv.StateSpace(noise=jv.EstimatedNoise()))
    assert abs(float(sol.stats["noise_level"]) / rel - 1) < 0.1
    # A wrong statement of the noise is inconsistent with the residual.
    low = jv.identify(noisy, jv.StateSpace(noise=jv.GaussianNoise(relative=rel / 10)), throw=False)
    assert _code(low) == jv.RESULTS.inconsistent_fit._value
    assert float(low.stats["residual_ratio"]) > 3


def test_overstated_noise_is_noise_dominated(chain_record):
    model, rec = chain_record
    noisy = jv.GaussianNoise(relative=0.01)(rec, key=jax.random.key(4))
    sol = jv.identify(
        noisy, jv.ConfigurationSpace(noise=jv.GaussianNoise(relative=1.0)), throw=False
    )
    assert _code(sol) in (jv.RESULTS.noise_dominated._value, jv.RESULTS.inconsistent_fit._value)
    with pytest.raises(jv.IdentificationError, match="stated noise|what the noise explains"):
        jv.identify(noisy, jv.ConfigurationSpace(noise=jv.GaussianNoise(relative=1.0)))


def test_bad_noise_argument():
    with pytest.raises(TypeError, match="`noise`"):
        jv.ConfigurationSpace(noise=0.01)
    with pytest.raises(TypeError, match="`noise`"):
        jv.StateSpace(noise="estimate")
    with pytest.raises(ValueError, match="`on`"):
        jv.EstimatedNoise(on=("q",))
    with pytest.raises(ValueError, match="max_relative_std"):
        jv.FitChecks(max_relative_std=-1.0)


def _study(identifier, noise, trials, method, key=0):
    model = _chain()
    st = jv.Study(
        model=model,
        excitation=_excitation(),
        ts=TS,
        noise=noise,
        identifier=identifier,
        simulator=jv.ZeroOrderHold(),
    )
    return jv.monte_carlo(st, trials=trials, key=jax.random.key(key), sampler=method, progress=False)


def _bias_over_spread(res, name):
    err = res.estimates[name] - res.truth[name][None]
    bias = np.abs(err.mean(axis=0))
    spread = err.std(axis=0, ddof=1)
    se = spread / np.sqrt(err.shape[0])
    nz = np.abs(res.truth[name]) > 0
    return float(np.max((bias / spread)[nz])), float(np.max((bias / se)[nz]))


@pytest.mark.slow
def test_monte_carlo_compensated_unbiased():
    # 2 % noise on x, v, a: plain least squares' bias dominates its spread in K; the
    # compensated estimate's bias is below its spread (and within a few Monte Carlo
    # standard errors of zero).
    noise = jv.GaussianNoise(relative=0.02)
    plain = _study(jv.ConfigurationSpace(), noise, 128, "gram")
    comp = _study(jv.ConfigurationSpace(noise=noise), noise, 128, "gram")
    assert plain.successful.all() and comp.successful.all()
    b_plain, _ = _bias_over_spread(plain, "K")
    b_comp, z_comp = _bias_over_spread(comp, "K")
    assert b_plain > 2.0
    assert b_comp < 0.5
    assert z_comp < 5.0
    assert float(np.mean(comp.errors["K"])) < 0.5 * float(np.mean(plain.errors["K"]))


@pytest.mark.parametrize(
    "noise",
    [jv.GaussianNoise(relative=0.02), jv.GaussianNoise(absolute=2e-4, on=("x", "v", "a", "f"))],
    ids=["relative", "absolute-with-force-noise"],
)
def test_gram_path_equals_explicit(noise):
    # The compensated estimate depends on the data only through the Gram matrix and the
    # sample count: the gram path reproduces every trial of the explicit one.
    ident = jv.StateSpace(noise=noise)
    a = _study(ident, noise, 8, "explicit")
    b = _study(ident, noise, 8, "gram")
    for nm in a.estimates:
        np.testing.assert_allclose(b.estimates[nm], a.estimates[nm], rtol=1e-7, atol=1e-9)
    np.testing.assert_array_equal(a.result, b.result)


@pytest.mark.slow
def test_wishart_matches_explicit_in_distribution():
    noise = jv.GaussianNoise(relative=0.02)
    ident = jv.ConfigurationSpace(noise=noise)
    e = _study(ident, noise, 160, "explicit", key=1)
    w = _study(ident, noise, 160, "wishart", key=2)
    for nm in ("M", "C", "K"):
        de, dw = e.estimates[nm], w.estimates[nm]
        se = np.sqrt(de.var(axis=0, ddof=1) / de.shape[0] + dw.var(axis=0, ddof=1) / dw.shape[0])
        z = np.abs(de.mean(axis=0) - dw.mean(axis=0)) / np.where(se > 0, se, 1.0)
        assert float(np.max(z)) < 4.5, nm
        ratio = dw.std(axis=0) / np.where(de.std(axis=0) > 0, de.std(axis=0), 1.0)
        nz = de.std(axis=0) > 0
        assert 0.7 < float(np.min(ratio[nz])) and float(np.max(ratio[nz])) < 1.4, nm


def test_reported_standard_errors_match_spread():
    # The compensated fit's first-order standard errors describe its Monte Carlo spread,
    # and plain least squares on noisy data says its covariance is biased.
    model = _chain()
    rec = jv.simulate(model, _excitation(), TS, simulator=jv.ZeroOrderHold())
    noise = jv.GaussianNoise(relative=0.02)
    ident = jv.ConfigurationSpace(noise=noise)
    keys = jax.random.split(jax.random.key(5), 64)

    def one(k):
        sol = jv.identify(noise(rec, key=k), ident, throw=False)
        return sol, sol.model.eigenvalues()

    sols, lam = jax.jit(jax.vmap(one))(keys)
    assert bool(jnp.all(sols.result == SUCCESS))
    emp = np.std(np.asarray(sols.model.K), axis=0, ddof=1)
    rep = np.median(np.asarray(sols.uncertainty.matrix_std["K"]), axis=0)
    nz = np.abs(np.asarray(model.K)) > 0
    ratio = rep[nz] / emp[nz]
    assert 0.6 < float(np.median(ratio)) < 1.6
    # Frequencies too: first-order propagation through the eigenvalues.
    wn = np.abs(np.asarray(lam)[:, 1::2])
    rep_w = np.median(np.asarray(sols.uncertainty.frequency_std), axis=0)
    r_w = rep_w / np.std(wn, axis=0, ddof=1)
    assert 0.5 < float(np.median(r_w)) < 2.0
    assert not bool(jnp.any(sols.uncertainty.biased))
    plain = jv.identify(noise(rec, key=keys[0]), jv.ConfigurationSpace())
    assert bool(plain.uncertainty.biased)
    lo, hi = plain.uncertainty.intervals()["K"]
    assert bool(jnp.all(hi >= lo))
    np.testing.assert_allclose(plain.uncertainty.matrices["K"], plain.model.K)


@pytest.mark.slow
def test_several_records_and_weights(chain_record):
    # Relative noise is relative to each record's own RMS; zero-weight samples do not count.
    model, rec = chain_record
    rec2 = jv.simulate(model, _excitation(seed=1), TS, simulator=jv.ZeroOrderHold())
    noise = jv.GaussianNoise(relative=0.01)
    d1 = noise(rec, key=jax.random.key(7))
    d2 = noise(
        jv.TimeRecord(t=rec2.t, x=2 * rec2.x, v=2 * rec2.v, a=2 * rec2.a, f=2 * rec2.f),
        key=jax.random.key(8),
    )
    sol = jv.identify([d1, d2], jv.ConfigurationSpace(noise=noise))
    plain = jv.identify([d1, d2], jv.ConfigurationSpace())
    assert matrix_errors(sol.model, model)["K"] < matrix_errors(plain.model, model)["K"]
    # Equal 0/1 weights change nothing but the sample count.
    w = np.ones(TS.shape[0])
    w[::7] = 0.0
    dw = jv.TimeRecord(t=d1.t, x=d1.x, v=d1.v, a=d1.a, f=d1.f, weights=w)
    keep = w > 0
    dk = jv.TimeRecord(t=d1.t[keep], x=d1.x[keep], v=d1.v[keep], a=d1.a[keep], f=d1.f[keep])
    a = jv.identify(dw, jv.ConfigurationSpace(noise=jv.GaussianNoise(absolute=1e-4)), throw=False)
    b = jv.identify(dk, jv.ConfigurationSpace(noise=jv.GaussianNoise(absolute=1e-4)), throw=False)
    np.testing.assert_allclose(a.model.K, b.model.K, rtol=1e-9)


def test_compensated_fit_vmaps_and_jits(chain_record):
    model, rec = chain_record
    noise = jv.GaussianNoise(relative=0.01)
    ident = jv.StateSpace(noise=noise)
    keys = jax.random.split(jax.random.key(9), 3)
    batched = jax.vmap(lambda k: jv.identify(noise(rec, key=k), ident, throw=False).model.MinvK)(
        keys
    )
    for i, k in enumerate(keys):
        one = jv.identify(noise(rec, key=k), ident).model.MinvK
        np.testing.assert_allclose(batched[i], one, rtol=1e-9, atol=1e-12)


def test_cli_compensated_least_squares(tmp_path, capsys, chain_record):
    import json

    from jaxvib._cli import main

    model, rec = chain_record
    noisy = jv.GaussianNoise(relative=0.02)(rec, key=jax.random.key(11))
    path, out = tmp_path / "rec.npz", tmp_path / "out.json"
    jv.save_record(path, noisy)
    args = ["identify", str(path), "--method", "configuration-space"]
    assert main(args + ["--noise-relative", "0.02", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "--noise-relative 0.02" in text and "standard error" in text
    res = json.loads(out.read_text())
    assert res["noise"] == {"model": "GaussianNoise", "on": ["x", "v", "a"], "relative": 0.02}
    assert res["standard_errors_biased"] is False
    std_k = np.array(res["standard_errors"]["matrices"]["K"])
    assert std_k.shape == (3, 3) and np.all(std_k > 0)
    comp_err = np.linalg.norm(np.array(res["matrices"]["K"]) - model.K) / np.linalg.norm(model.K)
    assert main(args + ["--json", str(out)]) == 0
    plain = json.loads(out.read_text())
    assert plain["standard_errors_biased"] is True
    plain_err = np.linalg.norm(np.array(plain["matrices"]["K"]) - model.K) / np.linalg.norm(model.K)
    assert comp_err < plain_err
    assert main(args + ["--noise-estimate"]) == 0
    capsys.readouterr()
    # Bad flags: exit 2 with a message naming them.
    assert main(args + ["--noise-relative", "0.01", "--noise-estimate"]) == 2
    assert "at most one of" in capsys.readouterr().err
    assert main(args + ["--noise-relative", "-1"]) == 2
    assert main(["identify", str(path), "--method", "chebyshev", "--noise-estimate"]) == 2
    assert "apply only to" in capsys.readouterr().err


def test_study_bound_beside_errors():
    # The Cramér-Rao bound (any unbiased estimator from the same noisy channels) lies
    # below the compensated least-squares errors; plotted as a line versus noise level.
    pytest.importorskip("matplotlib")
    import matplotlib

    matplotlib.use("Agg")
    from jaxvib.plotting import plot_error_vs_noise

    model = _chain()
    noise = jv.GaussianNoise(relative=0.01)
    st = jv.Study(
        model=model,
        excitation=_excitation(),
        ts=TS,
        noise=noise,
        identifier=jv.StateSpace(noise=noise),
        simulator=jv.ZeroOrderHold(),
    )
    sw = jv.sweep(
        st, trials=32, key=jax.random.key(0), noise_levels=[0.005, 0.02], bound=True, progress=False
    )
    for res in sw.results:
        b = res.summary["bound"]
        assert b["quantities"] == ["x", "v", "a"]
        rms = float(np.sqrt(np.mean(res.errors["MinvK"] ** 2)))
        assert 0 < b["MinvK"] < rms
    # The bound scales with the noise level (first order).
    ratio = sw.results[1].summary["bound"]["MinvK"] / sw.results[0].summary["bound"]["MinvK"]
    assert 3.5 < ratio < 4.5
    ax = plot_error_vs_noise(sw, "MinvK")
    assert len(ax.get_lines()) == 2
    with pytest.raises(ValueError, match="bound=True applies"):
        jv.sweep(st, trials=2, key=jax.random.key(0), record_lengths=[10.0], bound=True)
