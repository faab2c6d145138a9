"""Identifiability judged against the noise (`poorly_determined`) and fit consistency
(`inconsistent_fit`): the reproducers of issue 18 (items 1 and 3) as regression tests, and
good noisy fits that must stay `successful`."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvib as jv
from jaxvib import _lstsq

M = np.diag([1.0, 2, 1.5])
K = np.array([[3.0, -1, 0], [-1, 2, -1], [0, -1, 1.5]])
TS = jnp.linspace(0, 60, 601)


def _code(sol) -> int:
    return int(sol.result._value)


def _phases(shape, seed=0):
    return jnp.asarray(np.random.default_rng(seed).uniform(0, 2 * np.pi, shape))


@pytest.fixture(scope="module")
def one_force():
    m = jv.StructuralModel(M, 0.02 * K, K, B=np.eye(3)[:, :1])
    return m, jv.simulate(m, jv.Multisine(jnp.ones((1, 3)), jnp.array([0.3, 0.9, 1.7])), TS)


def test_noise_hides_rank_deficiency(one_force):
    # Issue 18, reproducer 1: rank_deficient on exact data, and with 1e-8 relative noise no
    # longer `successful` (it was, with M 115 % off).
    m, rec = one_force
    exact = jv.identify(rec, jv.ConfigurationSpace(), throw=False)
    assert _code(exact) == jv.RESULTS.rank_deficient._value
    noisy = jv.GaussianNoise(relative=1e-8)(rec, key=jax.random.key(0))
    sol = jv.identify(noisy, jv.ConfigurationSpace(), throw=False)
    assert _code(sol) == jv.RESULTS.poorly_determined._value
    assert float(sol.stats["relative_std"]) > 10
    assert int(sol.stats["statistical_rank"]) < int(sol.stats["unknowns"])
    with pytest.raises(jv.IdentificationError) as err:
        jv.identify(noisy, jv.ConfigurationSpace())
    msg = str(err.value)
    # The same explanation as the exact-data rank check: what is missing and what to do.
    assert "noise floor" in msg and "independent force channels or known_mass; 1 given" in msg
    assert "Undetermined unknowns involve" in msg
    # With the noise given, the compensated normal equations are indefinite: reported.
    given = jv.identify(
        noisy, jv.ConfigurationSpace(noise=jv.GaussianNoise(relative=1e-8)), throw=False
    )
    assert _code(given) == jv.RESULTS.noise_dominated._value
    # The remedy of the message works: a known mass identifies it.
    km = jv.identify(noisy, jv.ConfigurationSpace(known_mass=M))
    assert np.linalg.norm(km.model.K - K) / np.linalg.norm(K) < 1e-5


def test_noisy_duplicate_forces():
    m = jv.StructuralModel(M, 0.02 * K, K, B=np.eye(3))
    exc = jv.Multisine(jnp.ones((3, 3)), jnp.array([0.3, 0.9, 1.7]), jnp.zeros((3, 3)))
    clean = jv.simulate(m, exc, TS)
    # The same verdict whether the noise hides the rank deficiency (1e-8, 1e-9: singular
    # values above rcond, so the noise floor decides) or not (1e-10, 1e-12: the rank check).
    # At 1e-8 the verdict used to rest on eigenvalues lost to round-off (it flipped to
    # `successful`, M 84 % off, with XLA's legacy CPU fusion emitters).
    for rel in (1e-8, 1e-9, 1e-10, 1e-12):
        rec = jv.GaussianNoise(relative=rel)(clean, key=jax.random.key(0))
        sol = jv.identify(rec, jv.ConfigurationSpace(), throw=False)
        assert _code(sol) == jv.RESULTS.dependent_excitations._value, rel
        if int(sol.stats["rank"]) == 9:
            # Two directions of pure noise: far above `max_noise_to_signal` (2), and the
            # estimated level near the true one.
            assert float(sol.stats["noise_to_signal"]) > 10, rel
            assert 0.5 < float(sol.stats["noise_level"]) / rel < 2, rel
        assert int(sol.stats["statistical_rank"]) == 7, rel
    rec = jv.GaussianNoise(relative=1e-8)(clean, key=jax.random.key(0))
    with pytest.raises(jv.IdentificationError, match="same waveform on force channels 1 and 2"):
        jv.identify(rec, jv.ConfigurationSpace())


def test_noise_fractions_of_a_graded_regressor():
    # A regressor with singular values 3 ... 1e-8 (a direction at the noise floor beside
    # well-determined ones) and a diagonal noise energy: the noise fractions are the
    # generalized eigenvalues of (N_zz, Z_s^T Z_s), i.e. 1 / mu_k^2 for the singular values
    # mu_k of Z_s N_zz^(-1/2) (the reference, accurate to ~1e-8 even for the smallest). The
    # ones near 1 carry the noise-level estimate; an eigensolver applied to the graded
    # S^-1 V^T N_zz V S^-1 (norm 3e16) returned them with errors of ~1 (122 %).
    rng = np.random.default_rng(5)
    m, p = 200, 6
    Q, _ = np.linalg.qr(rng.normal(size=(m, p)))
    V, _ = np.linalg.qr(rng.normal(size=(p, p)))
    Z = (Q * np.array([3.0, 2.0, 1.0, 0.5, 0.1, 1e-8])) @ V.T
    U = Z @ rng.normal(size=(p, 2)) + 1e-9 * rng.normal(size=(m, 2))
    norms = np.linalg.norm(Z, axis=0)
    N, dN = np.zeros((p + 2, p + 2)), np.zeros((p + 2, p + 2))
    N[:p, :p] = np.diag(norms**2)
    dN[:p, :p] = np.diag(rng.uniform(0.5, 1.5, p) * norms**2)

    def ref(t):
        n_s = np.diag((N + t * dN)[:p, :p]) / norms**2
        return np.sort(1 / np.linalg.svd(Z / norms / np.sqrt(n_s), compute_uv=False) ** 2)

    def frac(t):
        out = _lstsq.solve_noisy(Z, U, np.ones(m), N + t * dN, compensate=False, estimate=False)
        return out.noise_fractions

    np.testing.assert_allclose(np.asarray(frac(0.0)), ref(0.0), rtol=1e-6)
    # Their derivatives (the symmetric eigenvalue derivative) against the reference's
    # central difference (the largest, 2e16, is left out: its difference is rougher).
    d = np.asarray(jax.jacfwd(frac)(0.0))
    np.testing.assert_allclose(d[:-1], ((ref(1e-4) - ref(-1e-4)) / 2e-4)[:-1], rtol=1e-6)


def test_noisy_unexcited_dof():
    # DOF 3 decoupled and undriven: its sensors read only noise (absolute noise).
    Kd = np.array([[3.0, -1, 0], [-1, 2, 0], [0, 0, 1.5]])
    m = jv.StructuralModel(M, 0.02 * Kd, Kd, B=np.eye(3)[:, :2])
    exc = jv.Multisine(jnp.ones((2, 3)), jnp.array([0.3, 0.9, 1.7]), _phases((2, 3)))
    noise = jv.GaussianNoise(absolute=1e-8)
    rec = noise(jv.simulate(m, exc, TS), key=jax.random.key(0))
    for ident in (jv.StateSpace(), jv.StateSpace(noise=noise)):
        sol = jv.identify(rec, ident, throw=False)
        assert _code(sol) != jv.RESULTS.successful._value
    with pytest.raises(jv.IdentificationError, match="DOF 3 is not excited"):
        jv.identify(rec, jv.StateSpace(noise=noise))


def test_monte_carlo_study_of_reproducer(one_force):
    # "a Monte Carlo study reports 8/8 trials successful with K 93 % off": now none is,
    # on the explicit and the exact Wishart path alike.
    m, _ = one_force
    study = jv.Study(
        model=m,
        excitation=jv.Multisine(jnp.ones((1, 3)), jnp.array([0.3, 0.9, 1.7])),
        ts=TS,
        noise=jv.GaussianNoise(relative=1e-8),
        identifier=jv.ConfigurationSpace(),
    )
    for method in ("explicit", "wishart"):
        res = jv.monte_carlo(study, trials=8, key=jax.random.key(1), sampler=method, progress=False)
        assert res.summary["successful"] == 0, method
        assert set(res.result_names()) <= {"poorly_determined", "rank_deficient"}


def test_pure_random_data_inconsistent():
    rng = np.random.default_rng(2)
    rec = jv.TimeRecord(
        t=np.arange(500.0),
        x=rng.normal(size=(500, 3)),
        v=rng.normal(size=(500, 3)),
        a=rng.normal(size=(500, 3)),
        f=rng.normal(size=(500, 3)),
    )
    for ident in (jv.ConfigurationSpace(), jv.StateSpace()):
        sol = jv.identify(rec, ident, throw=False)
        assert _code(sol) == jv.RESULTS.inconsistent_fit._value
        assert float(sol.stats["relative_residual"]) > 0.9
    with pytest.raises(jv.IdentificationError, match="does not explain the data"):
        jv.identify(rec, jv.ConfigurationSpace())


@pytest.fixture(scope="module")
def three_forces():
    exc = jv.Multisine(jnp.ones((3, 5)), jnp.array([0.3, 0.7, 0.9, 1.3, 1.7]), _phases((3, 5), 1))
    return exc


def test_shuffled_velocity_inconsistent(three_forces):
    m = jv.StructuralModel(M, 0.05 * K, K, B=np.eye(3))
    rec = jv.simulate(m, three_forces, TS)
    assert _code(jv.identify(rec, jv.ConfigurationSpace(), throw=False)) == 0
    perm = np.random.default_rng(3).permutation(TS.shape[0])
    bad = jv.TimeRecord(t=rec.t, x=rec.x, v=rec.v[perm], a=rec.a, f=rec.f, B=rec.B)
    sol = jv.identify(bad, jv.ConfigurationSpace(), throw=False)
    assert _code(sol) == jv.RESULTS.inconsistent_fit._value
    assert float(sol.stats["autocorrelation"]) > 0.5


def test_symmetric_model_of_circulatory_system(three_forces):
    Kc = K + np.array([[0, 0.3, 0], [-0.3, 0, 0], [0, 0, 0]])
    m = jv.StructuralModel(M, 0.05 * K, Kc, B=np.eye(3), symmetric=False)
    rec = jv.simulate(m, three_forces, TS)
    free = jv.identify(rec, jv.ConfigurationSpace())
    assert np.linalg.norm(free.model.K - Kc) / np.linalg.norm(Kc) < 1e-8
    sol = jv.identify(rec, jv.ConfigurationSpace(symmetric=True), throw=False)
    assert _code(sol) == jv.RESULTS.inconsistent_fit._value


def test_harmonic_amplitudes_at_wrong_frequencies():
    m = jv.StructuralModel(M, 0.02 * K, K, B=np.eye(3))
    omega = jnp.arange(6) * 0.25 + 0.4
    S, C = jv.harmonic_forces(6, 3)
    tests = eqx.filter_vmap(jv.Harmonic)(jnp.hypot(S, C), omega, jnp.arctan2(C, S))
    ts = jnp.concatenate([jnp.zeros(1), jv.settling_time(m) + jnp.linspace(0.0, 40.0, 161)])
    records = eqx.filter_vmap(lambda e: jv.simulate(m, e, ts))(tests)
    right = jv.harmonic_amplitudes(records, omega, model=m)
    assert bool(jnp.all(right.result == jv.RESULTS.successful))
    assert _code(jv.identify(right.record, jv.ConfigurationSpace(), throw=False)) == 0
    wrong = jv.harmonic_amplitudes(records, 1.1 * omega, model=m)
    assert bool(jnp.all(wrong.result == jv.RESULTS.inconsistent_fit))
    # The amplitudes carry the code; identifying them is never successful.
    assert _code(jv.identify(wrong.record, jv.ConfigurationSpace(), throw=False)) != 0


def _chain(n, B=None):
    c = np.array([1.2, 0.5, 1.0, 0.4, 1.5, 0.6, 1.1, 0.8])[:n]
    return jv.systems.spring_mass_chain(n, m=1.0, k=100.0, c=c, B=B)


@pytest.fixture(scope="module")
def white_chain():
    model = _chain(4)
    ts = jnp.arange(2000) * 0.05
    u = jax.random.normal(jax.random.key(0), (2000, 4))
    return model, jv.simulate(model, jv.Sampled(ts, u), ts, simulator=jv.ZeroOrderHold())


@pytest.mark.parametrize("rel", [1e-3, 1e-2])
def test_good_noisy_fits_stay_successful(white_chain, rel):
    # 1 % noise on a well-excited chain: plain least squares is biased (K several % off)
    # but the data are informative: neither poorly determined nor inconsistent.
    model, rec = white_chain
    noisy = jv.GaussianNoise(relative=rel)(rec, key=jax.random.key(1))
    for ident in (
        jv.ConfigurationSpace(),
        jv.StateSpace(),
        jv.ConfigurationSpace(noise=jv.GaussianNoise(relative=rel)),
        jv.StateSpace(noise=jv.EstimatedNoise()),
    ):
        sol = jv.identify(noisy, ident)
        assert float(sol.stats["relative_std"]) < 0.1
        assert float(sol.stats["autocorrelation"]) < 0.2
        assert abs(float(sol.stats.get("residual_ratio")) - 1) < 0.1 or np.isnan(
            float(sol.stats["residual_ratio"])
        )


def test_thresholds_are_settable(white_chain, one_force):
    model, rec = white_chain
    noisy = jv.GaussianNoise(relative=1e-2)(rec, key=jax.random.key(1))
    strict = jv.FitChecks(max_relative_std=1e-6)
    sol = jv.identify(noisy, jv.ConfigurationSpace(checks=strict), throw=False)
    assert _code(sol) == jv.RESULTS.poorly_determined._value
    off = jv.FitChecks(max_relative_std=float("inf"), max_noise_to_signal=float("inf"))
    _, rec1 = one_force
    noisy1 = jv.GaussianNoise(relative=1e-8)(rec1, key=jax.random.key(0))
    assert _code(jv.identify(noisy1, jv.ConfigurationSpace(checks=off), throw=False)) == 0
