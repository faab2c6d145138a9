"""Stabilisation diagram: true modes stable and selected, spurious ones not, on noisy data
with the order over-specified."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxvib as jv
from helpers import simulate_zoh


def test_true_modes_stable_spurious_not():
    B = np.zeros((8, 1))
    B[-1] = 1.0
    model = jv.systems.spring_mass_chain(c=2.0, B=B)
    w = np.asarray(model.natural_frequencies())
    m = 3000
    ts = jnp.arange(m) * 0.25 * np.pi / float(w[-1])
    rng = np.random.default_rng(1)
    exc = jv.Sampled(ts, rng.normal(size=(m, 1)), interpolation="zoh")
    rec = simulate_zoh(model, exc, ts)
    a = np.asarray(rec.a)
    a = a + 0.02 * a.std(axis=0) * rng.normal(size=a.shape)  # 2 % noise
    rec = jv.TimeRecord(t=rec.t, a=a, f=rec.f, B=rec.B)
    orders = range(8, 41, 2)  # the true order is 16
    d = jv.stabilisation_diagram(rec, orders)
    lam = np.asarray(model.eigenvalues())[1::2]
    wt, zt = np.abs(lam), -lam.real / np.abs(lam)
    # Exactly the 8 modes are selected, near the truth.
    assert d.frequencies.shape == (8,)
    np.testing.assert_allclose(d.frequencies, wt, rtol=2e-3)
    np.testing.assert_allclose(d.damping_ratios, zt, rtol=0.1)
    # At every order from 18 up (16 is the first holding them all), each true mode has a stable pole within 0.5 %.
    eig, stable = np.asarray(d.eigenvalues), np.asarray(d.stable)
    W = np.abs(eig)
    near = np.abs(W[:, :, None] - wt[None, None, :]) / wt < 5e-3  # (q, N, modes)
    for o, N in enumerate(orders):
        if N >= 18:
            assert np.all(np.any(near[o] & stable[o][:, None], axis=0)), N
    # Spurious poles (not near a true mode) are rarely stable: at most 3 % of them.
    spurious = np.isfinite(W) & ~np.any(near, axis=2)
    assert spurious.sum() > 50  # the over-specified orders do produce spurious poles
    assert (spurious & stable).sum() <= 0.03 * spurious.sum()
    # The selected shapes are the structure's (MAC with the model's complex modes).
    _, V = model.complex_modes()
    ref = np.asarray(V)[:8, 1::2]
    assert np.all(np.diag(np.asarray(jv.mac(d.mode_shapes, ref))) > 0.99)


def test_bad_orders():
    model = jv.systems.spring_mass_chain(n=2, B=np.array([[0.0], [1.0]]))
    ts = jnp.arange(400) * 0.5
    exc = jv.Sampled(ts, np.random.default_rng(0).normal(size=(400, 1)), interpolation="zoh")
    rec = simulate_zoh(model, exc, ts)
    with pytest.raises(ValueError, match="increasing"):
        jv.stabilisation_diagram(rec, [4, 2])
