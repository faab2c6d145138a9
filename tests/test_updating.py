"""Model updating from modes: eigen-derivatives vs finite differences, exact recovery of
theta (chain, truss, FE beam), undetermined parameters named, Berman beside it, noise and
uncertainties, jit/vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

import jaxvib as jv

EIGHT_DIGITS = 1e-8


def test_lowest_modes_match_scipy_and_finite_differences():
    b = jv.fe_beam(6, zones=3)
    M, _, K = (np.asarray(a) for a in b.matrices(b.theta))
    lam, Phi = jv.lowest_modes(jnp.asarray(K), jnp.asarray(M), 4)
    ref = sl.eigh(K, M, eigvals_only=True)[:4]
    np.testing.assert_allclose(lam, ref, rtol=1e-11)
    np.testing.assert_allclose(Phi.T @ M @ Phi, np.eye(4), atol=1e-11)

    def f(theta):
        M, _, K = b.matrices(theta)
        lam, Phi = jv.lowest_modes(K, M, 4)
        Phi = Phi * jnp.sign(Phi[-2:-1, :])  # fix the sign (tip displacement > 0)
        return jnp.concatenate([lam, Phi.ravel()])

    J = jax.jacfwd(f)(b.theta)
    h = 1e-6
    cols = []
    for i in range(b.theta.size):
        d = h * float(b.theta[i])
        cols.append((f(b.theta.at[i].add(d)) - f(b.theta.at[i].add(-d))) / (2 * d))
    Jfd = np.stack(cols, axis=1)
    assert np.max(np.abs(J - Jfd)) <= 1e-6 * np.max(np.abs(J))
    # Damping parameters do not move the undamped modes.
    assert np.all(J[:, 6:] == 0.0)


def test_repeated_eigenvalues_give_finite_derivatives():
    # The Table 1 truss: three rigid-body zeros and a triple 0.8485 rad/s.
    t = jv.parametrised_truss()

    def f(theta):
        M, _, K = t.matrices(theta)
        return jv.lowest_modes(K, M, 8)[0]

    J = jax.jacfwd(f)(t.theta)
    assert np.all(np.isfinite(J))


def _case(name):
    if name == "chain":
        pm = jv.parametrised_chain(8, m=np.linspace(90, 110, 8)).with_free(
            [f"k{i}" for i in range(1, 9)]
        )
        truth = pm.scaled({"k3": 0.8, "k6": 1.1})
        return pm, truth, [1, 3, 5, 7], range(8)
    if name == "truss":
        pm = jv.parametrised_truss(k=[30.0, 36, 42, 48, 40]).with_free(
            ["k1", "k2", "k3", "k4", "k5"]
        )
        return pm, pm.scaled({"k3": 0.85}), range(8), range(3, 8)
    pm = jv.fe_beam(10, zones=5).with_free([f"EI{i}" for i in range(1, 6)])
    return pm, pm.scaled({"EI2": 0.8, "EI5": 1.05}), list(range(0, 20, 2)), range(5)


@pytest.mark.parametrize("name", ["chain", "truss", "fe_beam"])
def test_exact_modes_recover_theta(name):
    pm, truth, sensors, modes = _case(name)
    data = jv.MeasuredModes.from_model(truth.model(), sensors, modes)
    sol = jv.update_model(pm, data)
    err = np.max(np.abs(np.asarray(sol.theta) / np.asarray(truth.theta) - 1))
    assert err <= EIGHT_DIGITS
    np.testing.assert_allclose(sol.stats["mac"], 1.0, atol=1e-12)
    assert np.all(np.asarray(sol.stats["pairs"]) == np.asarray(sol.stats["pairs_final"]))
    assert int(sol.stats["iterations"]) < 20
    # The updated model has the measured frequencies.
    w = np.asarray(sol.model.natural_frequencies())
    np.testing.assert_allclose(w[np.asarray(sol.stats["pairs"])], data.omega, rtol=1e-9)


def test_masses_and_stiffnesses_together_are_not_determined():
    # Frequencies and unscaled shapes fix K relative to M only: a common scale is free.
    pm = jv.parametrised_chain(3, m=[1.0, 2, 3], k=[4.0, 5, 6]).with_free(
        ["k1", "k2", "k3", "m1", "m2", "m3"]
    )
    data = jv.MeasuredModes.from_model(pm.scaled({"k2": 0.9}).model(), range(3), range(3))
    sol = jv.update_model(pm, data, throw=False)
    assert sol.result == jv.RESULTS.rank_deficient
    with pytest.raises(
        jv.IdentificationError, match="Only a combination of k1, k2, k3, m1, m2, m3"
    ):
        jv.update_model(pm, data)
    # Fixing the masses (known) makes it determined; regularisation also makes it unique.
    ok = jv.update_model(pm.with_free(["k1", "k2", "k3"]), data)
    np.testing.assert_allclose(ok.theta[:3], [4.0, 4.5, 6.0], rtol=1e-9)
    reg = jv.update_model(pm, data, regularisation=1e-2)
    assert reg.result == jv.RESULTS.successful


def test_berman_reproduces_the_modes_but_not_the_elements():
    # Berman's closed-form update (Eq. 38, with Wei's stiffness for k < n modes) fits the
    # four measured modes with full matrices but (the paper's caveat) is not unique: its K
    # is not the damaged chain's. The element update from the same modes is.
    pm, truth, _, _ = _case("chain")
    data = jv.MeasuredModes.from_model(truth.model(), range(8), range(4))
    prior = pm.model()
    bm = jv.berman_update(prior.M, data.shapes, data.omega, K_A=prior.K)
    Mb, Kb, E = np.asarray(bm.model.M), np.asarray(bm.model.K), np.asarray(data.shapes)
    E = E / np.sqrt(np.einsum("ik,ij,jk->k", E, Mb, E))
    np.testing.assert_allclose(E.T @ Kb @ E, np.diag(np.asarray(data.omega) ** 2), atol=1e-8)
    K_true = np.asarray(truth.model().K)
    assert np.max(np.abs(Kb - K_true)) > 1e-2 * np.max(np.abs(K_true))
    upd = jv.update_model(pm, data)
    np.testing.assert_allclose(upd.model.K, K_true, rtol=0, atol=1e-8 * np.max(np.abs(K_true)))


def test_noisy_modes_uncertainty_is_calibrated_under_vmap():
    pm, truth, sensors, modes = _case("truss")
    data = jv.MeasuredModes.from_model(truth.model(), sensors, modes)
    keys = jax.random.split(jax.random.key(3), 100)

    @jax.jit
    @jax.vmap
    def trial(key):
        sol = jv.update_model(pm, data.noisy(key, 0.01, 0.01), throw=False)
        return sol.theta[:5], sol.theta_std[:5], sol.result._value

    theta, std, res = trial(keys)
    assert np.all(np.asarray(res) == 0)
    sd = np.std(theta, axis=0)
    # Reported standard errors agree with the Monte Carlo scatter (within 30 %; the
    # sampling error of a 100-trial std is about 7 %).
    np.testing.assert_allclose(np.median(std, 0), sd, rtol=0.3)
    np.testing.assert_allclose(np.mean(theta, 0), truth.theta[:5], atol=float(4 * sd.max() / 10))


def test_bad_arguments():
    pm = jv.parametrised_chain(3)
    data = jv.MeasuredModes.from_model(pm.model(), [0, 2], [0, 1])
    with pytest.raises(TypeError, match="`modes` must be jaxvib.MeasuredModes"):
        jv.update_model(pm, (data.omega, data.shapes))
    with pytest.raises(ValueError, match="No free parameter of `parametrised` enters M or K"):
        jv.update_model(pm.with_free(["c1"]), data)
    with pytest.raises(ValueError, match="`shapes` must be \\(p, k\\)"):
        jv.MeasuredModes(data.omega, data.shapes[:, :1], [0, 2])
    with pytest.raises(ValueError, match="`sensors` must be 2 integer DOF indices"):
        jv.MeasuredModes(data.omega, data.shapes, [0.0, 2.0])
    big = jv.MeasuredModes(data.omega, data.shapes, [0, 5])
    with pytest.raises(ValueError, match="`modes.sensors` must be DOFs 0..2"):
        jv.update_model(pm, big)


@pytest.mark.parametrize(
    "pm, k, solver, rigid",
    [
        (jv.fe_beam(30, zones=3), 6, jv.SubspaceModes(), 0),
        # Free-free: the shift makes K + sM definite; the three rigid-body modes come first.
        (
            jv.parametrised_truss(k=[30.0, 36, 42, 48, 40]),
            6,
            jv.SubspaceModes(guard=1, block=8, shift=0.1),
            3,
        ),
        # Block-tridiagonal: 60 DOFs in 4 blocks of 16 (padded to 64), and the truss
        # (bandwidth 7) in one block; both from the dense matrices (`__call__`).
        (jv.fe_beam(30, zones=3), 6, jv.BandedModes(bandwidth=3), 0),
        (
            jv.parametrised_truss(k=[30.0, 36, 42, 48, 40]),
            6,
            jv.BandedModes(bandwidth=7, guard=1, block=8, shift=0.1),
            3,
        ),
    ],
)
def test_subspace_modes_match_dense_with_derivatives(pm, k, solver, rigid):
    def f(theta, eig):
        M, _, K = pm.matrices(theta)
        lam, Phi = eig(K, M, k)
        Phi = Phi[:, rigid:] * jnp.sign(Phi[:1, rigid:])
        return jnp.concatenate([lam[rigid:], Phi.ravel()])

    dense, sub = f(pm.theta, jv.DenseModes()), f(pm.theta, solver)
    np.testing.assert_allclose(sub, dense, rtol=0, atol=1e-8 * float(jnp.max(jnp.abs(dense))))
    Jd, Js = jax.jacfwd(f)(pm.theta, jv.DenseModes()), jax.jacfwd(f)(pm.theta, solver)
    np.testing.assert_allclose(Js, Jd, rtol=0, atol=1e-8 * float(jnp.max(jnp.abs(Jd))))


def test_l_curve_trades_residual_for_solution_norm():
    # Five stiffness zones from four modes at five sensors, 1 % noise.
    pm, truth, _, _ = _case("fe_beam")
    data = jv.MeasuredModes.from_model(truth.model(), [2, 6, 10, 14, 18], range(4))
    noisy = data.noisy(jax.random.key(0), 0.01, 0.01)
    lc = jv.l_curve(pm, noisy, jnp.logspace(-4, 2, 7))
    assert np.all(np.asarray(lc.updates.result._value) == 0)
    rho, eta = np.asarray(lc.residual_norm), np.asarray(lc.solution_norm)
    # More weight: larger misfit, smaller change from the prior (Tikhonov monotonicity).
    assert np.all(np.diff(rho) >= -1e-9 * rho.max())
    assert np.all(np.diff(eta) <= 1e-9 * eta.max())
    assert 0 < lc.corner < 6 and lc.weight_at_corner == float(lc.weights[lc.corner])
    with pytest.raises(ValueError, match="`weights` must be at least 3 positive"):
        jv.l_curve(pm, noisy, [1.0, 0.1, 0.01])


def test_free_free_beam_updates_with_the_default_eigensolver():
    # A free-free FE beam above the dense limit (54 DOFs): K is singular (two rigid-body
    # modes), and the default SubspaceModes needs no shift argument (with shift 0 its
    # Cholesky of K gave NaN).
    pm = jv.fe_beam(26, zones=2, support="free").with_free(["EI1", "EI2"])
    assert pm.n == 54
    truth = pm.scaled({"EI2": 0.8})
    data = jv.MeasuredModes.from_model(truth.model(), list(range(0, 54, 4)), range(2, 6))
    # Elastic modes against the continuous free-free beam, (beta L)^2 sqrt(EI / (m L^4))
    # (EI2 = 0.8 EI changes them; compare the nominal one through scipy instead) ...
    M, _, K = (np.asarray(a) for a in pm.matrices(pm.theta))
    ref = sl.eigh(K, M, eigvals_only=True)[:6]
    beta = np.array([4.730040744862704, 7.853204624095838])
    exact = beta**2 * np.sqrt(495.0 / (2.4 * 3.0**4))
    np.testing.assert_allclose(np.sqrt(ref[2:4]), exact, rtol=1e-4)
    lam, _ = jv.SubspaceModes()(jnp.asarray(K), jnp.asarray(M), 6)
    assert np.all(np.abs(np.asarray(lam[:2])) <= 1e-8 * ref[2])
    np.testing.assert_allclose(lam[2:], ref[2:], rtol=1e-8)
    sol = jv.update_model(pm, data)
    err = np.max(np.abs(np.asarray(sol.theta) / np.asarray(truth.theta) - 1))
    assert err <= EIGHT_DIGITS
    # The rigid-body modes (0 and 1) are never paired.
    assert np.all(np.asarray(sol.stats["pairs"]) >= 2)
    np.testing.assert_allclose(sol.stats["mac"], 1.0, atol=1e-10)


def test_subspace_block_close_to_n_recovers_theta():
    # 60 DOFs, 24 candidate modes: block 46 of 60, whose first inverse iterate from a random
    # start has numerically dependent columns (Y^T M Y singular; the Ritz step gave NaN
    # and update_model fit_not_converged at the prior before the QR basis).
    pm = jv.fe_beam(30, zones=5).with_free([f"EI{i}" for i in range(1, 6)])
    truth = pm.scaled({"EI2": 0.8, "EI5": 1.05})
    data = jv.MeasuredModes.from_model(truth.model(), list(range(0, 60, 6)), range(6))
    sol = jv.update_model(pm, data)
    err = np.max(np.abs(np.asarray(sol.theta) / np.asarray(truth.theta) - 1))
    assert err <= EIGHT_DIGITS


def test_fe_beam_confidence_intervals_cover():
    # Bounded Monte Carlo: 100 campaigns at 1 % noise on the modal data (4 modes at 5
    # sensors, 5 stiffness zones). The reported 95 % intervals theta +- 1.96 theta_std
    # (linearised, from the modal data's standard errors) must cover the truth at the
    # nominal rate: pooled over the 500 intervals within [0.90, 0.985] (binomial std of a
    # 500-interval rate ~1 %), and no zone below 0.85. Measured at 200 campaigns: 0.945-0.98
    # per zone (and 0.93-0.97 for a 60-DOF beam on the subspace path, 200 campaigns).
    pm, truth, _, _ = _case("fe_beam")
    data = jv.MeasuredModes.from_model(truth.model(), [2, 6, 10, 14, 18], range(4))

    @jax.jit
    @jax.vmap
    def trial(key):
        sol = jv.update_model(pm, data.noisy(key, 0.01, 0.01), throw=False)
        return sol.theta[:5], sol.theta_std[:5], sol.result._value

    theta, std, res = trial(jax.random.split(jax.random.key(7), 100))
    assert np.all(np.asarray(res) == 0)
    inside = np.abs(np.asarray(theta) - np.asarray(truth.theta[:5])) <= 1.959964 * np.asarray(std)
    assert 0.90 <= inside.mean() <= 0.985, inside.mean(axis=0)
    assert np.all(inside.mean(axis=0) >= 0.85), inside.mean(axis=0)
