"""ParametrisedLeastSquares: Eq. (2) in the element parameters. Exact recovery (chain,
truss, FE beam), undetermined parameters named, fixed parameters, jit/vmap, noise."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvib as jv
from helpers import EIGHT_DIGITS, GRIDS, drive_only, rich_excitations, simulate_zoh

CASES = {
    "chain": (
        lambda: jv.parametrised_chain(
            8, m=np.linspace(90, 110, 8), k=np.linspace(30, 40, 8), c=np.linspace(40, 50, 8)
        ),
        GRIDS["spring_mass_chain"],
    ),
    "truss": (lambda: jv.parametrised_truss(), GRIDS["plane_truss"]),
    "fe_beam": (lambda: jv.fe_beam(5), jnp.linspace(0.0, 1.0, 1001)),
}


@pytest.mark.parametrize("name", list(CASES))
def test_exact_data_recovers_theta(name):
    build, ts = CASES[name]
    pm = build()
    model = pm.model()
    rec = simulate_zoh(model, rich_excitations(model, "multisine"), ts)
    sol = jv.identify(rec, jv.ParametrisedLeastSquares(pm))
    err = np.max(np.abs(np.asarray(sol.stats["theta"]) / np.asarray(pm.theta) - 1))
    assert err <= EIGHT_DIGITS
    assert int(sol.stats["rank"]) == int(sol.stats["unknowns"]) == len(pm.names)
    np.testing.assert_allclose(sol.model.K, model.K, rtol=0, atol=1e-8 * float(jnp.max(model.K)))
    # The equation-error residual of exact data is rounding only.
    assert float(sol.stats["residual_norm"]) < 1e-10


def test_one_force_at_the_tip_determines_the_whole_chain():
    # 24 unknowns instead of 3 n^2 = 192: one force channel suffices (configuration-space
    # identification of full matrices needs n independent forces).
    pm = CASES["chain"][0]()
    model = pm.model()
    rec = drive_only(model, rich_excitations(model, "multisine"), GRIDS["spring_mass_chain"], [7])
    sol = jv.identify(rec, jv.ParametrisedLeastSquares(pm))
    assert np.max(np.abs(np.asarray(sol.stats["theta"]) / np.asarray(pm.theta) - 1)) <= EIGHT_DIGITS


def test_static_data_name_the_masses_and_dashpots():
    pm = jv.parametrised_chain(4)
    K = np.asarray(pm.model().K)
    F = np.random.default_rng(0).normal(size=(20, 4))
    X = np.linalg.solve(K, F.T).T
    zero = np.zeros_like(X)
    rec = jv.TimeRecord(jnp.arange(20.0), X, zero, zero, F, np.eye(4))
    ident = jv.ParametrisedLeastSquares(pm)
    sol = jv.identify(rec, ident, throw=False)
    assert sol.result == jv.RESULTS.rank_deficient
    theta = np.asarray(sol.stats["theta"])
    # Stiffnesses are determined; masses and dashpots are NaN, not numbers.
    np.testing.assert_allclose(theta[:4], 36.0, rtol=1e-12)
    assert np.all(np.isnan(theta[4:]))
    np.testing.assert_array_equal(sol.stats["determined"], [True] * 4 + [False] * 8)
    with pytest.raises(jv.IdentificationError, match="m1, m2, m3, m4, c1, c2, c3, c4 are not"):
        jv.identify(rec, ident)
    # Fixing the masses and dashpots at their known values makes the problem well posed.
    sol = jv.identify(rec, jv.ParametrisedLeastSquares(pm.with_free(["k1", "k2", "k3", "k4"])))
    np.testing.assert_allclose(sol.stats["theta"], pm.theta, rtol=1e-12)


def test_spring_that_never_stretches_is_named():
    # A 7-mass chain whose DOF 2 is recorded twice (as masses 2 and 3 of an 8-mass model):
    # spring k3 and dashpot c3 never stretch in these data.
    small = jv.systems.spring_mass_chain(7)
    rec = simulate_zoh(small, rich_excitations(small, "multisine"), GRIDS["spring_mass_chain"])
    dup = np.r_[0, 1, 1, 2, 3, 4, 5, 6]
    B = np.eye(8)[:, [0, 1, 3, 4, 5, 6, 7]]
    rec8 = jv.TimeRecord(rec.t, rec.x[:, dup], rec.v[:, dup], rec.a[:, dup], rec.f, B)
    ident = jv.ParametrisedLeastSquares(jv.parametrised_chain(8))
    with pytest.raises(jv.IdentificationError, match=r"k3, c3 are not determined") as err:
        jv.identify(rec8, ident)
    assert "k2" not in str(err.value) and "k4" not in str(err.value)


def test_jit_vmap_over_records_with_noise():
    pm = jv.parametrised_chain(4, m=[1.0, 2, 3, 4], k=[5.0, 6, 7, 8], c=[0.1, 0.2, 0.3, 0.4])
    model = pm.model()
    rec = simulate_zoh(model, rich_excitations(model, "multisine"), jnp.linspace(0, 60, 601))
    noise = jv.GaussianNoise(1e-3)
    keys = jax.random.split(jax.random.key(0), 64)
    ident = jv.ParametrisedLeastSquares(pm)

    @jax.jit
    @jax.vmap
    def trial(key):
        sol = jv.identify(noise(rec, key=key), ident, throw=False)
        return sol.stats["theta"], sol.stats["theta_std"], sol.result._value

    theta, std, res = trial(keys)
    assert np.all(np.asarray(res) == 0)
    # Noise in x, v, a biases equation-error least squares (errors in variables), but at
    # 0.1 % noise the bias is below 0.2 % (measured: <= 1e-4 for k, m; <= 8e-4 for c).
    mean, sd = np.mean(theta, 0), np.std(theta, 0)
    assert np.all(np.abs(mean / pm.theta - 1) < 2e-3)
    # The reported standard errors match the observed scatter (measured ratios 0.7-1.3).
    ratio = np.median(std, 0) / sd
    assert np.all((ratio > 0.5) & (ratio < 2)), ratio


def test_bad_arguments():
    with pytest.raises(TypeError, match="`parametrised` must be a jaxvib.ParametrisedModel"):
        jv.ParametrisedLeastSquares(jv.systems.spring_mass_chain())
    pm = jv.parametrised_chain(3)
    model = jv.systems.spring_mass_chain(4)
    rec = simulate_zoh(model, rich_excitations(model, "multisine"), jnp.linspace(0, 10, 101))
    with pytest.raises(ValueError, match="has 4 DOFs but `parametrised` has 3"):
        jv.identify(rec, jv.ParametrisedLeastSquares(pm))
