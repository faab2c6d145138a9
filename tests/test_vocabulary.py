"""One vocabulary (issue 11): the new names, and the old spellings still working for one
release with a DeprecationWarning; modal results with `result`/`stats` and `throw=`."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvib as jv

MODEL = jv.systems.example2()
TS = jnp.arange(401) * (np.pi / 20)
ZOH = jv.ZeroOrderHold()


@pytest.fixture(scope="module")
def free():
    return jv.simulate(MODEL, jv.Impulse([0.0, 1.0]), TS, simulator=ZOH)


def test_simulate_simulator_keyword_and_deprecated_method(free):
    with pytest.warns(DeprecationWarning, match="method="):
        old = jv.simulate(MODEL, jv.Impulse([0.0, 1.0]), TS, method=ZOH)
    np.testing.assert_array_equal(old.x, free.x)
    with pytest.raises(TypeError, match="simulator"), pytest.warns(DeprecationWarning):
        jv.simulate(MODEL, jv.Impulse([0.0, 1.0]), TS, simulator=ZOH, method=ZOH)
    with pytest.raises(TypeError, match="`simulator` must be"):
        jv.simulate(MODEL, jv.Impulse([0.0, 1.0]), TS, simulator="zoh")


def test_monte_carlo_sampler_keyword_and_deprecated_method():
    study = jv.Study(
        model=MODEL,
        excitation=jv.BangBang(jnp.array([1.0, 0.5]), jnp.array([0.3, 1.7])),
        ts=TS,
        noise=jv.GaussianNoise(relative=1e-3),
        identifier=jv.ConfigurationSpace(),
        simulator=ZOH,
    )
    kw = dict(trials=4, key=jax.random.key(0), chunk_size=4, progress=False)
    new = jv.monte_carlo(study, sampler="explicit", **kw)
    with pytest.warns(DeprecationWarning, match="sampler="):
        old = jv.monte_carlo(study, method="explicit", **kw)
    assert new.method == old.method == "explicit"
    np.testing.assert_array_equal(new.estimates["K"], old.estimates["K"])


def test_known_mass_everywhere():
    truth, prior = jv.systems.example1(), jv.systems.example1_prior()
    w, E = truth.modes()
    new = jv.berman_update(prior.M, E, w)
    assert new.result == jv.RESULTS.successful and float(new.stats["mass_change"]) > 0
    with pytest.warns(DeprecationWarning, match="known_mass"):
        old = jv.berman_update(M_A=prior.M, modes=E, omega=w)
    np.testing.assert_array_equal(old.model.M, new.model.M)
    with pytest.warns(DeprecationWarning, match="model.M"):
        np.testing.assert_array_equal(new.M, new.model.M)  # the old return's attribute
    with pytest.warns(DeprecationWarning, match="known_mass"):
        ff = jv.FreeForced(damped=False, prior_mass=prior.M)
    assert ff.known_mass is prior.M
    with pytest.warns(DeprecationWarning):
        assert ff.prior_mass is prior.M


def test_berman_dependent_modes_is_a_result_code():
    truth, prior = jv.systems.example1(), jv.systems.example1_prior()
    w, E = truth.modes()
    same = jnp.stack([E[:, 0], E[:, 0]], axis=1)
    sol = jv.berman_update(prior.M, same, w, throw=False)
    assert sol.result == jv.RESULTS.modes_not_independent
    with pytest.raises(jv.IdentificationError, match="berman_update"):
        jv.berman_update(prior.M, same, w)


def test_quantity_x_a_and_deprecated_kind():
    S, C = jv.harmonic_forces(3, MODEL.r)
    omega = jnp.array([0.3, 0.9, 2.0])
    rec = jv.steady_state(MODEL, omega, S, C, quantity="a")
    assert rec.quantity == "a"
    with pytest.warns(DeprecationWarning, match="kind"):
        old = jv.steady_state(MODEL, omega, S, C, kind="acceleration")
    assert old.quantity == "a"
    np.testing.assert_array_equal(old.response_sin, rec.response_sin)
    with pytest.warns(DeprecationWarning):
        assert rec.kind == "acceleration"
    with pytest.warns(DeprecationWarning, match="'x'"):
        r2 = jv.SteadyStateRecord(omega, S, C, rec.response_sin, rec.response_cos, "displacement")
    assert r2.quantity == "x"
    with pytest.warns(DeprecationWarning, match="'a'"):
        assert jv.Chebyshev(quantity="acceleration").quantity == "a"


def test_damped_modes_conventions_match_models(free):
    fit = jv.fit_damped_modes(free, n_modes=2)
    lam, ref = np.asarray(fit.value.eigenvalues()), np.asarray(MODEL.eigenvalues())
    assert lam.shape == (4,)
    np.testing.assert_allclose(lam, ref, rtol=1e-8)  # same order: conjugates adjacent
    np.testing.assert_allclose(fit.value.damping_ratios(), MODEL.damping_ratios(), rtol=1e-7)
    with pytest.warns(DeprecationWarning, match="damping_ratios"):
        np.testing.assert_allclose(fit.value.zeta, fit.value.damping_ratios()[1::2])


def test_modal_results_have_result_stats_and_throw(free):
    peaks = jv.spectral_peaks(free, 2)
    assert isinstance(peaks, jv.ModalFit) and peaks.result == jv.RESULTS.successful
    assert peaks.stats["prominence"].shape == (2,)
    with pytest.warns(DeprecationWarning, match="value.omega"):
        np.testing.assert_array_equal(peaks.omega, peaks.value.omega)
    # The free response itself realizes its two modes; one NaN sample in it, or a record
    # of NaN only, is non-finite data (not "no modes", which their NaN singular values
    # would otherwise suggest).
    x = np.asarray(free.x).copy()
    dt = float(free.t[1] - free.t[0])
    good = jv.era(x, dt=dt, order=4, throw=False)
    assert good.result == jv.RESULTS.successful
    np.testing.assert_allclose(
        np.sort(good.value.omega), np.sort(np.abs(np.asarray(MODEL.eigenvalues()).imag))[::2], rtol=1e-6
    )
    x[5, 0] = np.nan
    for bad in (x, x * np.nan):
        sol = jv.era(bad, dt=dt, order=4, throw=False)
        assert sol.result == jv.RESULTS.nonfinite_data
        with pytest.raises(jv.IdentificationError, match="era"):
            jv.era(bad, dt=dt, order=4)
