"""Parametrised models: the builders agree with systems.*, the FE beam converges to
Table 1, derivatives in theta, transforms and masks, and the argument checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

import jaxvib as jv
from jaxvib._reproduce.table1 import PRINTED


@pytest.mark.parametrize(
    "pm, ref",
    [
        (jv.parametrised_chain(), jv.systems.spring_mass_chain()),
        (
            jv.parametrised_chain(5, m=[1, 2, 3, 4, 5], k=[6, 7, 8, 9, 10], c=[0, 1, 0, 2, 3]),
            jv.systems.spring_mass_chain(
                5, m=[1, 2, 3, 4, 5], k=[6, 7, 8, 9, 10], c=[0, 1, 0, 2, 3]
            ),
        ),
        (jv.parametrised_truss(), jv.systems.plane_truss()),
        (
            jv.parametrised_truss(m=np.arange(1.0, 9.0), k=[1, 2, 3, 4, 5], dashpots=0.5),
            jv.systems.plane_truss(m=np.arange(1.0, 9.0), k=[1, 2, 3, 4, 5], dashpots=0.5),
        ),
    ],
)
def test_builders_equal_the_systems_matrices(pm, ref):
    model = pm.model()
    for name in ("M", "C", "K", "B"):
        np.testing.assert_array_equal(
            np.asarray(getattr(model, name)), np.asarray(getattr(ref, name))
        )


def test_names_and_nominal_values():
    c = jv.parametrised_chain(3, m=[1.0, 2, 3], k=4.0, c=0.0)
    assert c.names == ("k1", "k2", "k3", "m1", "m2", "m3", "c1", "c2", "c3")
    np.testing.assert_array_equal(c.theta, [4, 4, 4, 1, 2, 3, 0, 0, 0])
    assert c.theta.dtype == jnp.float64
    # Zero dashpots cannot be log-transformed.
    assert c.positive == (True,) * 6 + (False,) * 3
    assert jv.parametrised_truss().names[:6] == ("k1", "k2", "k3", "k4", "k5", "m1")
    b = jv.fe_beam(4, zones=2)
    assert b.names == ("EI1", "EI2", "m1", "m2", "c1", "c2") and b.n == 8


def test_fe_beam_converges_to_table1():
    printed = np.array(PRINTED["cantilever beam"])
    exact = jv.systems.cantilever_eigenvalues(6)
    errors = []
    for N in (5, 10, 20, 40):
        w = np.asarray(jv.fe_beam(N).model().natural_frequencies())[:6]
        # Consistent-mass Hermite elements converge from above (within the printed rounding).
        assert np.all(w >= printed - 0.5e-4)
        errors.append(w - exact)
    errors = np.array(errors)
    # Fourth-order convergence: each halving of h cuts the error by about 16 (>= 12 here).
    # (from N = 10 on; N = 5 is not yet asymptotic for the higher modes).
    assert np.all(errors[1:-1, 1:] / errors[2:, 1:] > 12)
    w40 = np.asarray(jv.fe_beam(40).model().natural_frequencies())[:6]
    np.testing.assert_allclose(w40, printed, rtol=3e-5)
    # The first mode already agrees with the printed value to its last digit.
    assert abs(w40[0] - printed[0]) < 1e-4


def test_fe_beam_matches_scipy_and_zones_are_physical():
    b = jv.fe_beam(6, zones=3)
    M, C, K = (np.asarray(a) for a in b.matrices(b.theta))
    w2 = sl.eigh(K, M, eigvals_only=True)
    np.testing.assert_allclose(np.asarray(b.model().natural_frequencies()), np.sqrt(w2), rtol=1e-10)
    # c = 2 zeta1 EI / omega_1: C = (2 zeta1/omega_1) K.
    np.testing.assert_allclose(C, K * float(b.theta[6] / b.theta[0]), rtol=1e-12)
    # Doubling EI everywhere multiplies the frequencies by sqrt(2).
    th = b.theta.at[:3].multiply(2.0)
    np.testing.assert_allclose(
        np.asarray(b.model(th).natural_frequencies()), np.sqrt(2 * w2), rtol=1e-10
    )


def test_shear_building_is_a_chain_of_storeys():
    sb = jv.shear_building(3, m=[2.0, 2.0, 1.0], k=[3.0, 2.0, 1.0], c=0.1)
    K = np.asarray(sb.model().K)
    np.testing.assert_array_equal(K, [[5, -2, 0], [-2, 3, -1], [0, -1, 1]])
    w = np.asarray(sb.model().natural_frequencies())
    np.testing.assert_allclose(w, np.sqrt(sl.eigh(K, np.diag([2.0, 2, 1]), eigvals_only=True)))


def test_model_is_differentiable_in_theta():
    t = jv.parametrised_truss(k=[30.0, 36, 42, 48, 40])

    def f(theta):
        return t.model(theta).natural_frequencies()[3:]

    J = jax.jacfwd(f)(t.theta)
    h = 1e-6
    Jfd = np.stack(
        [
            (f(t.theta.at[i].add(h)) - f(t.theta.at[i].add(-h))) / (2 * h)
            for i in range(t.theta.size)
        ],
        axis=1,
    )
    np.testing.assert_allclose(J, Jfd, rtol=1e-6, atol=1e-9)
    # vmap over parameter vectors.
    thetas = t.theta[None, :] * jnp.linspace(0.9, 1.1, 4)[:, None]
    ws = jax.vmap(f)(thetas)
    assert ws.shape == (4, 5)
    np.testing.assert_allclose(ws[1], f(thetas[1]), rtol=1e-12)


def test_masks_and_transforms():
    c = jv.parametrised_chain(3, c=0.0).with_free(["k1", "k3", "c2"])
    assert c.free_names == ("k1", "k3", "c2")
    z = c.to_unconstrained(jnp.array([72.0, 36.0, 0.5]))
    np.testing.assert_allclose(z, [np.log(2.0), 0.0, 0.5])
    np.testing.assert_allclose(c.from_unconstrained(z), [72.0, 36.0, 0.5])
    # Positive parameters stay positive for any z.
    assert float(c.from_unconstrained(jnp.array([-50.0, 0.0, 0.0]))[0]) > 0
    full = c.expand(jnp.array([1.0, 2.0, 3.0]))
    np.testing.assert_array_equal(np.asarray(full)[[0, 2, 7]], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(c.restrict(full), [1.0, 2.0, 3.0])
    d = c.scaled({"k3": 0.85})
    assert float(d.theta[2]) == pytest.approx(0.85 * 36.0)


def test_argument_errors_name_the_argument():
    with pytest.raises(ValueError, match="No parameter 'k9'"):
        jv.parametrised_chain(3).index("k9")
    with pytest.raises(ValueError, match="`theta` must hold all 9"):
        jv.parametrised_chain(3).model(jnp.ones(4))
    with pytest.raises(ValueError, match="`zones` must be a positive divisor"):
        jv.fe_beam(10, zones=3)
    with pytest.raises(ValueError, match="`m` must be positive"):
        jv.parametrised_chain(3, m=-1.0)
    with pytest.raises(ValueError, match="positive definite"):
        jv.parametrised_chain(2).model(jnp.array([1.0, 1, -1, 1, 0, 0]))
