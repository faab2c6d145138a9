"""Damage localisation: one truss bar at -15 % stiffness, 1 % noise on the modal data,
200 vmapped Monte Carlo campaigns; exact data; argument checks."""

import jax
import numpy as np
import pytest

import jaxvib as jv

BARS = ["k1", "k2", "k3", "k4", "k5"]


def _truss():
    # Unequal bars, so the reference truss has distinct frequencies (the Table 1 truss has a
    # triple one, whose mode shapes no measurement can pair one by one).
    pm = jv.parametrised_truss(k=[30.0, 36, 42, 48, 40]).with_free(BARS)
    ref = jv.MeasuredModes.from_model(pm.model(), range(8), range(3, 8))
    dam = jv.MeasuredModes.from_model(pm.scaled({"k3": 0.85}).model(), range(8), range(3, 8))
    return pm, ref, dam


def test_exact_data_give_the_damage_exactly():
    pm, ref, dam = _truss()
    out = jv.localise_damage(pm, ref, dam)
    assert out.names == tuple(BARS)
    np.testing.assert_allclose(out.relative_change, [0, 0, -0.15, 0, 0], atol=1e-9)
    np.testing.assert_array_equal(out.flagged, [False, False, True, False, False])
    assert "k3" in out.report().splitlines()[3] and "<--" in out.report().splitlines()[3]


def test_monte_carlo_damaged_bar_flagged_undamaged_not():
    pm, ref, dam = _truss()

    @jax.jit
    @jax.vmap
    def campaign(key):
        k1, k2 = jax.random.split(key)
        out = jv.localise_damage(
            pm, ref.noisy(k1, 0.01, 0.01), dam.noisy(k2, 0.01, 0.01), throw=False
        )
        return out.flagged, out.result._value, out.relative_change

    flagged, result, rel = campaign(jax.random.split(jax.random.key(42), 200))
    assert np.all(np.asarray(result) == 0)
    rate = np.mean(np.asarray(flagged), axis=0)
    assert rate[2] >= 0.95
    # Every undamaged bar (the test asks for one) at or below 5 %; the level is 0.99, so
    # about 1 % is expected (measured 0.5-2 %).
    assert np.all(np.delete(rate, 2) <= 0.05), rate
    # The estimated loss is unbiased to within its Monte Carlo error.
    assert (
        abs(float(np.mean(rel[:, 2])) + 0.15) < 3 * float(np.std(rel[:, 2])) / np.sqrt(200) + 1e-3
    )


def test_bad_arguments():
    pm, ref, dam = _truss()
    with pytest.raises(ValueError, match="`level` must lie in"):
        jv.localise_damage(pm, ref, dam, level=95)
    fewer = jv.MeasuredModes.from_model(pm.model(), range(4), range(3, 8))
    with pytest.raises(ValueError, match="same sensors"):
        jv.localise_damage(pm, ref, fewer)
