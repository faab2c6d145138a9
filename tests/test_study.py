"""Monte Carlo studies: reproducibility across devices, chunks and interruptions; the exact
Wishart fast path against explicit noise; failed trials inside a batch."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvib as jv
from jaxvib._study import _trials

SRC = str(Path(jv.__file__).resolve().parents[1])

# A small study shared by every test (one shape, so few compilations): a 3-DOF chain under
# independent bang-bang forces, 201 samples, exact zero-order-hold simulation.
MODEL = jv.systems.spring_mass_chain(3)
EXC = jv.BangBang(jnp.ones(3), np.array([0.25, 0.45, 0.7]), np.array([0.0, 1.0, 2.0]))
TS = jnp.linspace(0.0, 100.0, 201)


def study(identifier=jv.ConfigurationSpace(), noise=jv.GaussianNoise(relative=0.01)):
    return jv.Study(
        model=MODEL,
        excitation=EXC,
        ts=TS,
        noise=noise,
        identifier=identifier,
        simulator=jv.ZeroOrderHold(),
    )


KEY = jax.random.key(7)


CHUNK = 32  # one chunk shape across the tests, so compiled programs are reused


def _run(s, **kw):
    kw.setdefault("progress", False)
    kw.setdefault("chunk_size", CHUNK)
    return jv.monte_carlo(s, key=KEY, **kw)


def _same(a, b):
    np.testing.assert_array_equal(a.result, b.result)
    np.testing.assert_array_equal(a.eigenvalues, b.eigenvalues)
    for nm in a.estimates:
        np.testing.assert_array_equal(a.estimates[nm], b.estimates[nm])
        np.testing.assert_array_equal(a.errors[nm], b.errors[nm])


@pytest.mark.parametrize("method", ["explicit", "wishart"])
def test_same_results_across_chunk_sizes(method):
    a = _run(study(), trials=64, sampler=method)
    b = _run(study(), trials=64, chunk_size=24, sampler=method)
    _same(a, b)  # bitwise
    assert a.method == method and a.summary["successful"] == 64


def test_same_results_on_one_and_two_host_devices(tmp_path):
    out = tmp_path / "two.npz"
    code = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        import jax, numpy as np, jaxvib as jv
        from test_study import study
        assert len(jax.devices()) == 2, jax.devices()
        for m in ("wishart",):
            r = jv.monte_carlo(study(), trials=64, key=jax.random.key(7), chunk_size=64,
                               sampler=m, progress=False)
            np.savez({str(out)!r}.replace(".npz", "_" + m + ".npz"), lam=r.eigenvalues,
                     K=r.estimates["K"], result=r.result)
    """)
    env = dict(os.environ, PYTHONPATH=SRC, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=300)
    for m in ("wishart",):  # the sharding does not depend on the method
        one = _run(study(), trials=64, sampler=m)
        with np.load(str(out).replace(".npz", f"_{m}.npz")) as two:
            np.testing.assert_array_equal(two["result"], one.result)
            # Equal to rounding: XLA's CPU kernels may split work differently when the cores
            # are two devices, and the regressor's condition number (~1e4) amplifies it.
            np.testing.assert_allclose(two["K"], one.estimates["K"], rtol=1e-9, atol=0)
            np.testing.assert_allclose(two["lam"], one.eigenvalues, rtol=1e-9, atol=0)


def test_resume_after_interruption_gives_identical_statistics(tmp_path, monkeypatch):
    full = _run(study(), trials=128)
    part = _run(study(), trials=128, path=tmp_path, max_chunks=2)
    assert not part.complete and part.trials == 64
    assert sorted(p.name for p in tmp_path.glob("chunk_*.npz")) == [
        "chunk_000000.npz",
        "chunk_000001.npz",
    ]
    calls = []
    real = _trials.run_chunk
    monkeypatch.setattr(
        "jaxvib._study._monte_carlo.run_chunk", lambda *a: calls.append(1) or real(*a)
    )
    resumed = _run(study(), trials=128, path=tmp_path)
    assert resumed.complete and len(calls) == 2  # only the two missing chunks
    _same(full, resumed)
    sf, sr = (
        full.summary["matrix_relative_error"]["K"],
        resumed.summary["matrix_relative_error"]["K"],
    )
    for field in ("mean", "std", "quantiles", "mean_se", "std_se", "quantiles_se"):
        np.testing.assert_array_equal(sf[field], sr[field])
    assert json.loads((tmp_path / "meta.json").read_text())["trials"] == 128
    with pytest.raises(ValueError, match="different study"):
        _run(study(noise=jv.GaussianNoise(relative=0.02)), trials=128, path=tmp_path)


def test_wishart_and_explicit_paths_agree_in_distribution():
    # Independent keys: the two samples differ, their distributions must not. Each entry's
    # mean and standard deviation must agree within 4.5 combined Monte Carlo standard errors.
    s = study(noise=jv.GaussianNoise(relative=0.05))
    fast = jv.monte_carlo(
        s, trials=1024, key=jax.random.key(1), sampler="wishart", progress=False, chunk_size=CHUNK
    )
    ref = jv.monte_carlo(
        s, trials=1024, key=jax.random.key(2), sampler="explicit", progress=False, chunk_size=CHUNK
    )
    assert fast.summary["successful"] == ref.summary["successful"] == 1024
    worst_mean = worst_std = 0.0
    for nm in fast.estimates:
        f, r = fast.summary["estimate_error"][nm], ref.summary["estimate_error"][nm]
        z_mean = np.abs(f["mean"] - r["mean"]) / np.hypot(f["mean_se"], r["mean_se"])
        z_std = np.abs(f["std"] - r["std"]) / np.hypot(f["std_se"], r["std_se"])
        worst_mean, worst_std = max(worst_mean, z_mean.max()), max(worst_std, z_std.max())
    assert worst_mean < 4.5 and worst_std < 4.5, (worst_mean, worst_std)
    # The noise is large enough that the test can fail: the bias is many standard errors.
    k = fast.summary["estimate_error"][next(iter(fast.estimates))]
    assert np.max(np.abs(k["mean"]) / k["mean_se"]) > 10


def test_gram_path_matches_explicit_trial_by_trial():
    a = _run(study(), trials=32, sampler="explicit")
    b = _run(study(), trials=32, sampler="gram")
    for nm in a.estimates:
        np.testing.assert_allclose(b.estimates[nm], a.estimates[nm], rtol=1e-7, atol=1e-9)


def test_bartlett_sampler_has_wishart_moments():
    q, dof, N = 3, 7, 4000
    L = jax.vmap(lambda k: _trials.bartlett(k, q, dof))(jax.random.split(jax.random.key(3), N))
    W = np.asarray(jnp.einsum("nij,nkj->nik", L, L))
    np.testing.assert_allclose(W.mean(0), dof * np.eye(q), atol=4 * np.sqrt(2 * dof / N))
    var = W.var(0)
    expect = dof * (np.ones((q, q)) + np.eye(q))  # Var W_ij = dof (1 + delta_ij)
    np.testing.assert_allclose(var, expect, rtol=0.15)


class SensorDropout(eqx.Module):
    """Gaussian noise, and in a random third of the trials the displacement sensor at DOF 2
    reads zero: those trials are rank deficient."""

    noise: jv.GaussianNoise

    def __call__(self, record, *, key):
        k1, k2 = jax.random.split(key)
        rec = self.noise(record, key=k1)
        dead = jax.random.uniform(k2) < 1 / 3
        x = rec.x.at[:, 1].set(jnp.where(dead, 0.0, rec.x[:, 1]))
        return jv.TimeRecord(t=rec.t, x=x, v=rec.v, a=rec.a, f=rec.f, B=rec.B)


def test_failed_trials_are_codes_and_the_rest_of_the_batch_is_intact():
    noise = SensorDropout(jv.GaussianNoise(relative=0.01))
    s = study(noise=noise)
    res = _run(s, trials=32, sampler="auto")
    assert res.method == "explicit"  # a custom noise model has no exact fast path
    names = res.result_names()
    assert set(names) == {"successful", "rank_deficient"}
    assert res.summary["successful"] == names.count("successful")
    record = jv.simulate(MODEL, EXC, TS, simulator=jv.ZeroOrderHold())
    ok = [i for i, nm in enumerate(names) if nm == "successful"][:2]
    bad = [i for i, nm in enumerate(names) if nm == "rank_deficient"][:1]
    for i in ok + bad:
        noisy = noise(record, key=jax.random.fold_in(KEY, i))
        sol = jv.identify(noisy, jv.ConfigurationSpace(), throw=False)
        assert bool(sol.result == jv.RESULTS.successful) == (names[i] == "successful")
        if i in ok:
            np.testing.assert_allclose(res.estimates["K"][i], sol.model.K, rtol=1e-10)
    assert np.all(np.isfinite(res.summary["matrix_relative_error"]["K"]["quantiles"]))
    with pytest.raises(ValueError, match="not exact"):
        _run(s, trials=8, sampler="wishart")


def test_too_few_samples_is_a_code_in_the_fast_path():
    # 4 kept samples < 9 unknowns. The compressed (gram) path identifies from a 12-row
    # square root of the Gram matrix, so the sample count that matters is the original
    # one: the override from `identifier.min_samples` must report not_enough_samples, as
    # the explicit path does. (The Wishart path needs at least as many samples as the 12
    # raw columns, so it cannot meet this case; `auto` falls back to explicit here.)
    for sampler in ("gram", "explicit", "auto"):
        sw = jv.sweep(
            study(), trials=16, key=KEY, record_lengths=[1.5], progress=False, sampler=sampler
        )
        assert sw.results[0].method == ("explicit" if sampler == "auto" else sampler)
        assert set(sw.results[0].result_names()) == {"not_enough_samples"}


def test_sweep_over_noise_levels_and_record_lengths():
    sw = jv.sweep(
        study(),
        trials=64,
        key=KEY,
        noise_levels=[0.002, 0.02],
        record_lengths=[50.0, 100.0],
        progress=False,
    )
    assert [p["noise_level"] for p in sw.points] == [0.002, 0.002, 0.02, 0.02]
    med = [r.summary["matrix_relative_error"]["K"]["quantiles"][2] for r in sw.results]
    assert med[2] > 3 * med[0] and med[3] > 3 * med[1]  # more noise, more error
    assert med[1] < med[0]  # a longer record averages the noise down
    with pytest.raises(ValueError, match="multiple"):
        jv.sweep(study(), trials=8, key=KEY, sampling_intervals=[0.75], progress=False)


def test_use_host_devices_refuses_after_jax_started():
    jax.devices()
    with pytest.raises(RuntimeError, match="before any JAX computation"):
        jv.use_host_devices(len(jax.devices()) + 1)
