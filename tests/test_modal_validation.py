"""MAC, MPC, real modes, pairing, prediction fit and FRF estimates (jaxvib._modal)."""

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

import jaxvib as jv
from helpers import simulate_zoh


def test_mac_against_formula_and_invariances():
    rng = np.random.default_rng(0)
    phi = rng.normal(size=(6, 3)) + 1j * rng.normal(size=(6, 3))
    psi = rng.normal(size=(6, 4))
    M = np.asarray(jv.mac(phi, psi))
    ref = np.array(
        [
            [
                abs(np.vdot(phi[:, i], psi[:, j])) ** 2
                / (np.vdot(phi[:, i], phi[:, i]).real * psi[:, j] @ psi[:, j])
                for j in range(4)
            ]
            for i in range(3)
        ]
    )
    np.testing.assert_allclose(M, ref, rtol=1e-12)
    auto = np.asarray(jv.mac(phi))
    np.testing.assert_allclose(np.diag(auto), 1.0, rtol=1e-12)
    # Complex scaling does not change the MAC.
    np.testing.assert_allclose(jv.mac(phi * (2 - 3j), psi * -4.0), M, rtol=1e-12)
    assert float(jv.mac(jnp.array([1.0, 0.0]), jnp.array([0.0, 1.0]))[0, 0]) == 0.0
    with pytest.raises(ValueError, match="same sensors"):
        jv.mac(phi, psi[:5])


def test_mpc_real_modes_and_complexity():
    real = np.array([[1.0, 0.3], [-0.5, 1.0], [0.2, -0.7]])
    rotated = real * np.exp(1j * np.array([0.4, -1.1]))[None, :]
    np.testing.assert_allclose(jv.mpc(rotated), 1.0, rtol=1e-12)
    np.testing.assert_allclose(jv.mode_complexity(rotated), 0.0, atol=1e-12)
    back = np.asarray(jv.real_modes(rotated))
    expect = real / real[np.argmax(np.abs(real), axis=0), [0, 1]][None, :]
    np.testing.assert_allclose(back, expect, atol=1e-12)
    travelling = np.array([1.0, 1j])  # circular: maximally complex
    np.testing.assert_allclose(jv.mpc(travelling), 0.0, atol=1e-12)


def test_pair_modes_recovers_permutation():
    model = jv.systems.spring_mass_chain(c=np.linspace(1.0, 5.0, 8))
    lam, V = model.complex_modes()
    lam, phi = np.asarray(lam)[1::2], np.asarray(V)[:8, 1::2]  # Im > 0 half
    perm = np.array([3, 0, 7, 1, 6, 2, 5, 4])
    pairing = jv.pair_modes(lam[perm] * (1 + 1e-4), phi[:, perm] * 1j, lam, phi)
    np.testing.assert_array_equal(np.asarray(pairing.index), np.argsort(perm))
    np.testing.assert_allclose(pairing.mac, 1.0, rtol=1e-10)
    np.testing.assert_allclose(pairing.frequency_error, 1e-4, rtol=1e-6)


def _record(model, m, seed):
    w = np.asarray(model.natural_frequencies())
    dt = 0.25 * np.pi / float(w[-1])
    ts = jnp.arange(m) * dt
    exc = jv.Sampled(ts, np.random.default_rng(seed).normal(size=(m, model.r)), interpolation="zoh")
    rec = simulate_zoh(model, exc, ts)
    return jv.TimeRecord(t=rec.t, a=rec.a, f=rec.f, B=rec.B)


def test_held_out_prediction_fit():
    B = np.zeros((8, 1))
    B[-1] = 1.0
    model = jv.systems.spring_mass_chain(c=4.0, B=B)
    train, test = _record(model, 1500, 0), _record(model, 1500, 1)
    sol = jv.identify(train, jv.Subspace())
    real = jv.RealisationModel.from_stats(sol.stats)
    yp, ym = jv.predict(real, test)
    fit = np.asarray(jv.nrmse_fit(yp, ym))
    assert fit.shape == (8,) and np.all(fit > 100 - 1e-6)
    # A perturbed model predicts worse: the measure can fail.
    bad = jv.RealisationModel(A=real.A * 0.999, B=real.B, C=real.C, D=real.D, dt=real.dt)
    assert np.all(np.asarray(jv.nrmse_fit(*jv.predict(bad, test))) < 99.0)


def test_frf_estimate_matches_scipy_welch_and_model():
    B = np.zeros((8, 1))
    B[-1] = 1.0
    model = jv.systems.spring_mass_chain(c=4.0, B=B)
    rec = _record(model, 4096, 2)
    est = jv.frf_estimate(rec, nperseg=256)
    u, y = np.asarray(rec.f[:, 0]), np.asarray(rec.a[:, 3])
    _, Puu = scipy.signal.welch(u, nperseg=256)
    _, Puy = scipy.signal.csd(u, y, nperseg=256)
    _, Pyy = scipy.signal.welch(y, nperseg=256)
    np.testing.assert_allclose(est.H1[:, 3, 0], (Puy / Puu)[1:], rtol=1e-9)
    np.testing.assert_allclose(est.H2[:, 3, 0], (Pyy / np.conj(Puy))[1:], rtol=1e-9)
    np.testing.assert_allclose(est.coherence[:, 3], (np.abs(Puy) ** 2 / (Puu * Pyy))[1:], rtol=1e-9)
    # Where the coherence is high, H1 is close to the identified model's discrete FRF.
    sol = jv.identify(rec, jv.Subspace())
    H = np.asarray(jv.RealisationModel.from_stats(sol.stats).frequency_response(est.omega))[:, 3, 0]
    est = jv.frf_estimate(rec, nperseg=512)
    H = np.asarray(jv.RealisationModel.from_stats(sol.stats).frequency_response(est.omega))[:, 3, 0]
    good = np.asarray(est.coherence[:, 3]) > 0.9
    assert good.sum() > 100
    assert np.median(np.abs(np.asarray(est.H1[:, 3, 0])[good] - H[good]) / np.abs(H[good])) < 0.05
