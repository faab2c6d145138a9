"""Measurement models: noise levels (statistically), keys, which quantities, realised force."""

import jax
import numpy as np
import pytest

import jaxvib as jv

M_SAMPLES = 20000
T = np.linspace(0.0, 100.0, M_SAMPLES)
# Three channels of very different scale, so per-channel RMS scaling is visible.
SCALES = np.array([1e-3, 1.0, 50.0])
X = SCALES[None, :] * np.sin(np.outer(T, [0.7, 1.3, 2.1]) + 0.3)
F = 2.0 * np.cos(np.outer(T, [0.4, 0.9]))
B = np.eye(3)[:, :2]
RECORD = jv.TimeRecord(t=T, x=X, v=2 * X, a=-X, f=F, B=B)
# The sample standard deviation of m Gaussian values is within ~5/sqrt(2m) of sigma
# with overwhelming probability (5 standard errors): 2.5% here.
STAT_TOL = 5 / np.sqrt(2 * M_SAMPLES)


def rms(a):
    return np.sqrt(np.mean(np.asarray(a) ** 2, axis=0))


def test_relative_noise_per_channel_matches_the_requested_level():
    noisy = jv.GaussianNoise(relative=0.02)(RECORD, key=jax.random.key(0))
    for q in ("x", "v", "a"):
        e = np.asarray(getattr(noisy, q)) - np.asarray(getattr(RECORD, q))
        ratio = e.std(axis=0) / (0.02 * rms(getattr(RECORD, q)))
        np.testing.assert_allclose(ratio, 1.0, atol=STAT_TOL)
        assert np.all(np.abs(e.mean(axis=0)) < 5 * e.std(axis=0) / np.sqrt(M_SAMPLES))
    np.testing.assert_array_equal(noisy.f, RECORD.f)  # default: force not corrupted
    np.testing.assert_array_equal(noisy.t, RECORD.t)
    np.testing.assert_array_equal(noisy.B, RECORD.B)


def test_absolute_noise_has_the_given_standard_deviation():
    noisy = jv.GaussianNoise(absolute=1e-3, on=("x",))(RECORD, key=jax.random.key(1))
    e = np.asarray(noisy.x) - X
    np.testing.assert_allclose(e.std(axis=0) / 1e-3, 1.0, atol=STAT_TOL)
    np.testing.assert_array_equal(noisy.v, RECORD.v)


def test_same_key_same_noise_and_independent_quantities():
    noise = jv.GaussianNoise(relative=0.01, on=("x", "v"))
    a = noise(RECORD, key=jax.random.key(3))
    b = noise(RECORD, key=jax.random.key(3))
    c = noise(RECORD, key=jax.random.key(4))
    np.testing.assert_array_equal(a.x, b.x)
    assert not np.allclose(a.x, c.x)
    # v = 2x, so identical noise draws would make the normalised errors equal.
    ex = (np.asarray(a.x) - X) / (0.01 * rms(X))
    ev = (np.asarray(a.v) - 2 * X) / (0.01 * rms(2 * X))
    assert abs(np.corrcoef(ex[:, 1], ev[:, 1])[0, 1]) < 0.05


def test_noise_on_the_measured_force():
    noisy = jv.GaussianNoise(relative=0.05, on=("f",))(RECORD, key=jax.random.key(5))
    e = np.asarray(noisy.f) - F
    np.testing.assert_allclose(e.std(axis=0) / (0.05 * rms(F)), 1.0, atol=STAT_TOL)
    np.testing.assert_array_equal(noisy.x, RECORD.x)


def test_realised_force_differs_from_the_commanded_one():
    exc = jv.Harmonic([1.0, 2.0], [0.5, 0.8])
    ts = np.linspace(0.0, 50.0, 5001)
    real = jv.realised(exc, ts, jv.GaussianNoise(relative=0.1), key=jax.random.key(6))
    assert isinstance(real, jv.Sampled) and real.r == 2
    commanded = np.asarray(exc.sample(ts))
    e = np.asarray(real.sample(ts)) - commanded
    np.testing.assert_allclose(
        e.std(axis=0) / (0.1 * rms(commanded)), 1.0, atol=5 / np.sqrt(2 * 5001)
    )
    # Linear interpolation between the noisy samples.
    mid = (ts[:-1] + ts[1:]) / 2
    np.testing.assert_allclose(
        real.sample(mid), (real.sample(ts[:-1]) + real.sample(ts[1:])) / 2, atol=1e-14
    )


def test_measure_selects_quantities_and_dofs():
    rec = jv.measure(RECORD, quantities=("a", "f"), dofs=[0, 2])
    assert rec.x is None and rec.v is None
    np.testing.assert_array_equal(rec.a, -X[:, [0, 2]])
    np.testing.assert_array_equal(rec.B, B[[0, 2]])
    np.testing.assert_array_equal(rec.f, F)
    full = jv.measure(RECORD)
    np.testing.assert_array_equal(full.x, RECORD.x)


def test_noise_model_rejects_bad_settings():
    with pytest.raises(ValueError, match="exactly one of `relative=` or `absolute=`"):
        jv.GaussianNoise()
    with pytest.raises(ValueError, match="exactly one of"):
        jv.GaussianNoise(relative=0.1, absolute=1.0)
    with pytest.raises(ValueError, match="`on` must name some of"):
        jv.GaussianNoise(relative=0.1, on=("q",))
    with pytest.raises(ValueError, match="`relative` must be non-negative"):
        jv.GaussianNoise(relative=-0.1)
    with pytest.raises(ValueError, match="lacks"):
        jv.GaussianNoise(relative=0.1)(jv.TimeRecord(t=T, x=X), key=jax.random.key(0))
    with pytest.raises(ValueError, match="`quantities` must be some of"):
        jv.measure(RECORD, quantities=("x", "q"))
    # A single quantity may be given as a string.
    assert jv.GaussianNoise(relative=0.1, on="f").on == ("f",)
