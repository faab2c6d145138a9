"""Excitations: values against their formulas, switching instants, sampling, gradients
and argument checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvib as jv

T = np.linspace(0.0, 30.0, 301)


def test_harmonic_is_eq_22():
    a, w, ph = np.array([1.0, 2.0, 0.5]), np.array([0.3, 0.7, 1.1]), np.array([0.0, 1.0, -2.0])
    f = np.asarray(jv.Harmonic(a, w, ph).sample(T))
    np.testing.assert_allclose(
        f, a[None, :] * np.sin(w[None, :] * T[:, None] + ph[None, :]), atol=1e-14
    )
    # Scalar omega is shared by the channels; phases default to zero.
    g = np.asarray(jv.Harmonic(a, 0.7).sample(T))
    np.testing.assert_allclose(g, a[None, :] * np.sin(0.7 * T[:, None]), atol=1e-14)
    assert jv.Harmonic(2.0, 1.0).r == 1


def test_bang_bang_is_sign_of_sine_away_from_switches():
    a, w, ph = np.array([1.0, 0.1]), np.array([0.2, 1.3]), np.array([0.4, -1.0])
    exc = jv.BangBang(a, w, ph)
    f = np.asarray(exc.sample(T))
    ref = a[None, :] * np.sign(np.sin(w[None, :] * T[:, None] + ph[None, :]))
    np.testing.assert_array_equal(f, ref)


def test_bang_bang_jump_times_cover_the_span_and_include_every_switch():
    w, ph = np.array([0.2, 1.3]), np.array([0.4, -1.0])
    exc = jv.BangBang([1.0, 0.1], w, ph)
    jumps = np.asarray(exc.jump_times(0.0, 30.0))
    assert np.all(np.diff(jumps) >= 0)
    assert jumps.max() > 30.0  # some lie beyond the span (harmless), shape stays static
    inside = jumps[(jumps >= 0) & (jumps <= 30)]
    # Every switch in the span, computed independently: t = (k pi - phi) / omega.
    expected = []
    for wi, pi in zip(w, ph, strict=True):
        k = np.arange(np.ceil(pi / np.pi), np.floor((30 * wi + pi) / np.pi) + 1)
        expected.extend((k * np.pi - pi) / wi)
    np.testing.assert_allclose(inside, np.sort([t for t in expected if 0 < t <= 30]), rtol=1e-14)
    # A later window starts after t0 (switches before it are not listed).
    later = np.asarray(exc.jump_times(10.0, 12.0))
    assert later.min() > 10.0 - 1e-12


def test_bang_bang_is_constant_between_its_listed_switches():
    # Between consecutive listed instants the force is one of the two levels and equals
    # the sign of the sine there; across each instant exactly one channel flips.
    exc = jv.BangBang([1.0, 0.5, 2.0], [0.31, 1.7, 2.9], [0.2, 2.0, -0.7])
    jumps = np.asarray(exc.jump_times(0.0, 100.0))
    jumps = jumps[jumps <= 100.0]  # beyond t1 the fast channel's list has ended
    mids = (jumps[:-1] + jumps[1:]) / 2
    f = np.asarray(exc.sample(mids))
    a, w, ph = (np.asarray(q) for q in (exc.amplitudes, exc.omega, exc.phases))
    np.testing.assert_array_equal(
        f, a[None, :] * np.sign(np.sin(w[None, :] * mids[:, None] + ph[None, :]))
    )
    assert np.all(np.sum(f[1:] != f[:-1], axis=1) == 1)
    # Never the zero that sign(sin) gives on a switch.
    assert np.all(np.abs(np.asarray(exc.sample(jumps))) == a[None, :])


def test_bang_bang_needs_max_switches_when_traced():
    with pytest.raises(ValueError, match="max_switches"):
        jax.jit(lambda w: jv.BangBang([1.0], w).jump_times(0.0, 10.0))(1.0)
    ok = jax.jit(lambda w: jv.BangBang([1.0], w, max_switches=4).jump_times(0.0, 10.0))(1.0)
    np.testing.assert_allclose(ok, np.pi * np.arange(1, 5), rtol=1e-14)


def test_bang_bang_too_few_switches_is_an_error_not_silent():
    with pytest.raises(Exception, match="max_switches=...\\) is too small"):
        jv.BangBang([1.0], 1.0, max_switches=2).jump_times(0.0, 10.0)


def test_swept_sine_instantaneous_frequency():
    exc = jv.SweptSine([1.0, 2.0], 0.1, [1.0, 2.0], 50.0, [0.0, 0.5])
    t = jnp.linspace(0.0, 50.0, 11)
    # d(phase)/dt = omega0 + (omega1 - omega0) t / T.
    phase = lambda t: jnp.arcsin(jv.SweptSine([1.0, 1.0], 0.1, [1.0, 2.0], 50.0)(t))
    early = jnp.array([0.0, 0.5, 1.0])  # phase < pi/2: arcsin on its principal branch
    rate = jax.jit(jax.vmap(jax.jacfwd(phase)))(early)
    np.testing.assert_allclose(rate[:, 0], 0.1 + 0.9 * early / 50, rtol=1e-12)
    np.testing.assert_allclose(rate[:, 1], 0.1 + 1.9 * early / 50, rtol=1e-12)
    f = np.asarray(exc.sample(t))
    tn = np.asarray(t)[:, None]
    ref = np.array([1.0, 2.0])[None, :] * np.sin(
        0.1 * tn
        + 0.5 * (np.array([1.0, 2.0])[None, :] - 0.1) / 50 * tn**2
        + np.array([0.0, 0.5])[None, :]
    )
    np.testing.assert_allclose(f, ref, atol=1e-13)


def test_impulse_is_zero_force_plus_an_initial_impulse():
    exc = jv.Impulse([0.0, 1.0])
    np.testing.assert_array_equal(exc.sample(T), np.zeros((301, 2)))
    np.testing.assert_array_equal(exc.initial_velocity_impulse(), [0.0, 1.0])
    assert jv.Harmonic([1.0], 1.0).initial_velocity_impulse() is None
    assert jv.Harmonic([1.0], 1.0).jump_times(0.0, 1.0) is None


def test_multisine_is_a_sum_of_harmonics():
    rng = np.random.default_rng(0)
    a, w, ph = rng.normal(size=(2, 5)), np.linspace(0.1, 2.0, 5), rng.uniform(0, 6, (2, 5))
    f = np.asarray(jv.Multisine(a, w, ph).sample(T))
    ref = np.einsum("rl,mrl->mr", a, np.sin(w[None, None, :] * T[:, None, None] + ph[None, :, :]))
    np.testing.assert_allclose(f, ref, atol=1e-13)
    assert jv.Multisine(a[0], w).r == 1


def test_sampled_interpolates_linearly_or_holds():
    ts = np.array([0.0, 1.0, 3.0, 4.0])
    v = np.array([[0.0, 1.0], [2.0, 1.0], [-2.0, 0.0], [1.0, 5.0]])
    q = np.array([-1.0, 0.0, 0.5, 2.0, 3.0, 3.9, 10.0])
    lin = np.asarray(jv.Sampled(ts, v).sample(q))
    for i in range(2):
        np.testing.assert_allclose(lin[:, i], np.interp(q, ts, v[:, i]), atol=1e-15)
    zoh = np.asarray(jv.Sampled(ts, v, interpolation="zoh").sample(q))
    np.testing.assert_array_equal(zoh, v[[0, 0, 0, 1, 2, 2, 3]])
    np.testing.assert_array_equal(jv.Sampled(ts, v).jump_times(0.0, 4.0), ts)
    assert jv.Sampled(ts, v[:, 0]).r == 1


def test_excitations_differentiate_in_their_parameters():
    t = 2.3
    g = jax.jit(jax.grad(lambda w: jv.Harmonic([2.0], w, [0.5])(t)[0]))(0.7)
    np.testing.assert_allclose(g, 2.0 * t * np.cos(0.7 * t + 0.5), rtol=1e-13)
    g = jax.jit(jax.grad(lambda a: jv.BangBang([a], 0.7, [0.5])(t)[0]))(2.0)
    np.testing.assert_allclose(g, np.sign(np.sin(0.7 * t + 0.5)), rtol=1e-13)
    g = jax.jit(jax.grad(lambda w1: jv.SweptSine([1.0], 0.1, w1, 10.0)(t)[0]))(1.0)
    np.testing.assert_allclose(
        g, 0.5 * t**2 / 10.0 * np.cos(0.1 * t + 0.5 * 0.9 / 10 * t**2), rtol=1e-12
    )


BAD = [
    (lambda: jv.Harmonic(np.ones((2, 2)), 1.0), "`amplitudes` must be a scalar or a 1-D"),
    (
        lambda: jv.Harmonic([1.0, 2.0], [1.0, 2.0, 3.0]),
        r"`omega` must have one value per force channel \(2\)",
    ),
    (lambda: jv.Harmonic([1.0, 2.0], 1.0, [0.0, 1.0, 2.0]), "`phases` must have one value"),
    (lambda: jv.BangBang([1.0], 0.0), "`omega` must be positive"),
    (lambda: jv.BangBang([1.0], -1.0), "`omega` must be positive"),
    (lambda: jv.BangBang([1.0], np.nan), "`omega` must be positive and finite"),
    (lambda: jv.BangBang([1.0], 1.0, max_switches=0), "`max_switches` must be a positive int"),
    (lambda: jv.BangBang([1.0], 1.0, max_switches=2.5), "`max_switches` must be a positive int"),
    (lambda: jv.SweptSine([1.0], 0.1, 1.0, 0.0), "`duration` must be positive"),
    (lambda: jv.SweptSine([1.0], 0.1, 1.0, [1.0, 2.0]), "`duration` must be a scalar"),
    (lambda: jv.SweptSine([1.0, 2.0], [0.1, 0.2, 0.3], 1.0, 1.0), "`omega0` must have one value"),
    (lambda: jv.Impulse(np.ones((2, 2))), "`impulse` must be a scalar or a 1-D"),
    (
        lambda: jv.Multisine(np.ones((2, 3)), [1.0, 2.0]),
        "`omegas` must have one frequency per harmonic",
    ),
    (lambda: jv.Multisine(np.ones((2, 3, 1)), [1.0]), r"`amplitudes` must be \(r, L\)"),
    (
        lambda: jv.Multisine(np.ones((2, 3)), [1.0, 2.0, 3.0], np.ones((3, 2))),
        "`phases` must have shape",
    ),
    (lambda: jv.Sampled([0.0, 1.0, 1.0], [1.0, 2.0, 3.0]), "`ts` must be strictly increasing"),
    (lambda: jv.Sampled([0.0, 1.0, 2.0], [1.0, 2.0]), "`values` must be"),
    (lambda: jv.Sampled([0.0, 1.0], [1.0, np.nan]), "`values` contains NaN"),
    (lambda: jv.Sampled([0.0, np.nan], [1.0, 2.0]), "`ts` contains NaN"),
    (lambda: jv.Sampled([0.0, 1.0], [1.0, 2.0], interpolation="cubic"), "`interpolation` must be"),
]


@pytest.mark.parametrize("build, msg", BAD)
def test_excitations_reject_bad_arguments(build, msg):
    with pytest.raises(ValueError, match=msg):
        build()
