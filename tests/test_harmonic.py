"""Nonresonant harmonic steady-state identification, Eqs. (22)-(32)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvib as jv
from helpers import EIGHT_DIGITS, matrix_errors, rel_err, state_space_errors

K = 30
# The paper's thirty frequencies, 0.60 ... 0.89 rad/s in steps of 0.01 (RECONSTRUCTION.md).
PAPER_OMEGA = 0.60 + 0.01 * np.arange(K)
# Bands outside the natural frequencies. Chain: Table 1 spans 0.1107 ... 1.1796. Truss: its
# three rigid-body modes sit at 0, so "below" can only mean below the lowest *flexible*
# frequency 0.4592 (every positive frequency is above the rigid-body modes); its highest is
# 1.1086.
BANDS = {
    ("spring_mass_chain", "below"): np.linspace(0.02, 0.10, K),
    ("spring_mass_chain", "above"): np.linspace(1.20, 2.00, K),
    ("plane_truss", "below"): np.linspace(0.05, 0.45, K),
    ("plane_truss", "above"): np.linspace(1.12, 2.00, K),
}
SYSTEMS = {"spring_mass_chain": jv.systems.spring_mass_chain, "plane_truss": jv.systems.plane_truss}
SUCCESS = jv.RESULTS.successful


def _ok(sol):
    return bool(sol.result == SUCCESS)


def _check_both(model, record, tol=EIGHT_DIGITS):
    cs = jv.identify(record, jv.ConfigurationSpace())
    ss = jv.identify(record, jv.StateSpace())
    assert max(matrix_errors(cs.model, model).values()) <= tol
    assert max(state_space_errors(ss.model, model).values()) <= tol
    return cs, ss


@pytest.mark.parametrize("quantity", ["x", "a"])
def test_paper_truss_thirty_frequencies(quantity):
    truss = jv.systems.plane_truss()
    S, C = jv.harmonic_forces(K, truss.r)
    record = jv.steady_state(truss, PAPER_OMEGA, S, C, quantity=quantity)
    assert record.quantity == quantity
    _check_both(truss, record)


@pytest.mark.parametrize("case", list(BANDS), ids=lambda c: "-".join(c))
def test_bands_outside_the_natural_frequencies(case):
    name, band = case
    model = SYSTEMS[name]()
    w = np.asarray(model.natural_frequencies())
    omega = BANDS[case]
    flexible = w[w > 1e-6]
    if band == "below":
        assert omega.max() < flexible.min()
    else:
        assert omega.min() > flexible.max()
    S, C = jv.harmonic_forces(K, model.r)
    _check_both(model, jv.steady_state(model, omega, S, C, quantity="a"))


def test_rows_follow_eqs_25_to_31():
    # Independent oracle: the time-domain rows of Eq. (2) at t = 0 and t = pi/(2 omega) are
    # the cosine and sine components of the steady response.
    from jaxvib._identify._rows import as_rows

    model = jv.systems.spring_mass_chain(n=3)
    omega = np.array([0.3, 0.7])
    S, C = jv.harmonic_forces(2, 3)
    H = np.asarray(jv.frequency_response(model, omega))
    X = np.einsum("knr,kr->kn", H, np.asarray(C) - 1j * np.asarray(S))

    def at(t, power):  # the (power)-th derivative of x at time t, per test k
        return ((1j * omega[:, None]) ** power * X * np.exp(1j * omega * t)[:, None]).real

    quarter = np.pi / (2 * omega)
    for quantity in ("x", "a"):
        rows = as_rows(jv.steady_state(model, omega, S, C, quantity=quantity))
        assert rows.steady
        for q, power in (("x", 0), ("v", 1), ("a", 2)):
            got = np.asarray(getattr(rows, q))
            sin_part = np.stack([at(tq, power)[k] for k, tq in enumerate(quarter)])
            np.testing.assert_allclose(got[:2], sin_part, rtol=1e-12, atol=1e-14)  # Eq. 25/30
            np.testing.assert_allclose(got[2:], at(0.0, power), rtol=1e-12, atol=1e-14)  # 26/31
        np.testing.assert_array_equal(np.asarray(rows.f), np.vstack([S, C]))  # Eqs. 27-28


@pytest.mark.parametrize("pattern", ["same_at_every_frequency", "shared_ramp"])
def test_equal_phases_are_dependent_and_reported(pattern):
    truss = jv.systems.plane_truss()
    k, i = np.meshgrid(np.arange(K), np.arange(truss.r), indexing="ij")
    if pattern == "same_at_every_frequency":
        phases = 0.4 * i  # phi_ik = phi_i: the same phases at every frequency
    else:
        phases = 0.3 * k + 0.0 * i  # one linear ramp shared by every channel
    S, C = jv.harmonic_forces(K, truss.r, phases=phases)
    record = jv.steady_state(truss, PAPER_OMEGA, S, C)
    for identifier in (jv.ConfigurationSpace(), jv.StateSpace()):
        sol = jv.identify(record, identifier, throw=False)
        assert sol.result == jv.RESULTS.dependent_excitations
        with pytest.raises(jv.IdentificationError, match="harmonic_forces") as info:
            jv.identify(record, identifier)
        assert "span only" in str(info.value) and "same force pattern" in str(info.value)


def test_symmetric_and_known_mass():
    truss = jv.systems.plane_truss()
    S, C = jv.harmonic_forces(K, truss.r)
    record = jv.steady_state(truss, PAPER_OMEGA, S, C)
    sym = jv.identify(record, jv.ConfigurationSpace(symmetric=True))
    assert max(matrix_errors(sym.model, truss).values()) <= EIGHT_DIGITS
    assert np.array_equal(np.asarray(sym.model.K), np.asarray(sym.model.K).T)
    # Known mass: one force channel suffices for the chain (configuration space otherwise
    # needs n independent force patterns).
    chain1 = jv.systems.spring_mass_chain(B=np.eye(8)[:, :1])
    S1, C1 = jv.harmonic_forces(K, 1)
    rec1 = jv.steady_state(chain1, np.linspace(0.12, 1.17, K), S1, C1)
    for symmetric in (False, True):
        sol = jv.identify(rec1, jv.ConfigurationSpace(known_mass=chain1.M, symmetric=symmetric))
        errs = matrix_errors(sol.model, chain1)
        assert errs["C"] <= EIGHT_DIGITS and errs["K"] <= EIGHT_DIGITS


def _pbh_uncontrollable(model, tol=1e-9) -> int:
    """Independent oracle: eigenvalues of A that fail the PBH rank test for (A, B)."""
    A, B = (np.asarray(q) for q in model.state_space())
    bad = 0
    for lam in np.linalg.eigvals(A):
        s = np.linalg.svd(np.hstack([A - lam * np.eye(A.shape[0]), B]), compute_uv=False)
        bad += int(s[-1] < tol * s[0])
    return bad


@pytest.mark.parametrize(
    "name, dofs, identifiable",
    [
        ("spring_mass_chain", [0], True),  # one force suffices for the chain
        ("plane_truss", [0, 1, 2], False),  # u1, v1, u2: no moment, rigid rotation lost
        ("plane_truss", [0, 1, 2, 3], True),  # the paper's four, in DOF order
        ("plane_truss", [0, 1, 3], True),  # three suffice when they exert a moment
    ],
)
def test_minimum_excitations_state_space(name, dofs, identifiable):
    model = SYSTEMS[name](B=np.eye(8)[:, dofs])
    assert (_pbh_uncontrollable(model) == 0) == identifiable
    omega = PAPER_OMEGA if name == "plane_truss" else np.linspace(0.12, 1.17, K)
    S, C = jv.harmonic_forces(K, len(dofs))
    sol = jv.identify(jv.steady_state(model, omega, S, C), jv.StateSpace(), throw=False)
    assert _ok(sol) == identifiable
    if identifiable:
        assert max(state_space_errors(sol.model, model).values()) <= EIGHT_DIGITS
    else:
        assert sol.result == jv.RESULTS.rank_deficient
        with pytest.raises(jv.IdentificationError, match="do not reach every mode"):
            jv.identify(jv.steady_state(model, omega, S, C), jv.StateSpace())


def test_minimum_number_of_frequencies_state_space():
    # 2K rows must cover 2n + r unknowns per equation: K >= (2n + r) / 2.
    truss4 = jv.systems.plane_truss(B=np.eye(8)[:, :4])
    kmin = (2 * 8 + 4 + 1) // 2
    for k, ok in ((kmin, True), (kmin - 1, False)):
        S, C = jv.harmonic_forces(k, 4)
        rec = jv.steady_state(truss4, np.linspace(0.5, 1.0, k), S, C)
        sol = jv.identify(rec, jv.StateSpace(), throw=False)
        assert _ok(sol) == ok
        if ok:
            assert max(state_space_errors(sol.model, truss4).values()) <= EIGHT_DIGITS
        else:
            assert sol.result == jv.RESULTS.not_enough_samples
            with pytest.raises(jv.IdentificationError, match=f"at least {kmin} frequencies"):
                jv.identify(rec, jv.StateSpace())


def test_harmonic_forces():
    S, C = jv.harmonic_forces(K, 8, amplitudes=2.0)
    assert S.shape == C.shape == (K, 8)
    np.testing.assert_allclose(np.hypot(S, C), 2.0, rtol=1e-14)
    F = np.vstack([S, C])
    s = np.linalg.svd(F, compute_uv=False)
    assert s[-1] / s[0] > 0.1  # well conditioned, not merely independent
    phases = np.random.default_rng(0).uniform(0, 2 * np.pi, (4, 3))
    S2, C2 = jv.harmonic_forces(4, 3, amplitudes=np.array([1.0, 2.0, 3.0]), phases=phases)
    np.testing.assert_allclose(np.arctan2(C2, S2) % (2 * np.pi), phases, atol=1e-12)
    np.testing.assert_allclose(np.hypot(S2, C2)[2], [1.0, 2.0, 3.0], rtol=1e-14)
    with pytest.raises(ValueError, match="phases"):
        jv.harmonic_forces(4, 3, phases=np.zeros((3, 4)))
    with pytest.raises(ValueError, match="amplitudes"):
        jv.harmonic_forces(4, 3, amplitudes=np.ones(5))
    with pytest.raises(ValueError, match="`K`"):
        jv.harmonic_forces(0, 3)


def test_settling_time():
    chain = jv.systems.spring_mass_chain()
    # C = (c/k) K with M = m I: alpha_1 = (c/k) omega_1^2 / 2, omega_1 from Table 1.
    w1 = float(chain.natural_frequencies()[0])
    alpha = 45.0 / 36.0 * w1**2 / 2
    assert abs(float(jv.settling_time(chain, 1e-6)) - np.log(1e6) / alpha) <= 1e-8 / alpha
    truss = jv.systems.plane_truss()  # rigid-body modes are left out
    assert np.isfinite(float(jv.settling_time(truss)))
    undamped = jv.systems.spring_mass_chain(c=0.0)
    assert float(jv.settling_time(undamped)) == np.inf


@pytest.fixture(scope="module")
def truss_records():
    """The paper's thirty tests on the truss simulated from rest, long enough to settle."""
    truss = jv.systems.plane_truss()
    omega = jnp.asarray(PAPER_OMEGA)
    S, C = jv.harmonic_forces(K, truss.r)
    settle = float(jv.settling_time(truss))
    period = 2 * np.pi / PAPER_OMEGA[0]
    # One sample at rest, then two periods of the slowest test after the settling time.
    ts = jnp.concatenate([jnp.zeros(1), settle + jnp.linspace(0.0, 2 * period, 41)])
    excitations = eqx.filter_vmap(lambda a, w, p: jv.Harmonic(a, w, p))(
        jnp.hypot(S, C), omega, jnp.arctan2(C, S)
    )
    records = eqx.filter_jit(eqx.filter_vmap(lambda e: jv.simulate(truss, e, ts)))(excitations)
    return truss, omega, S, C, records


@pytest.mark.parametrize("quantity", ["x", "a"])
def test_amplitudes_from_time_histories(truss_records, quantity):
    truss, omega, S, C, records = truss_records
    amps = jv.harmonic_amplitudes(records, omega, quantity=quantity, model=truss)
    assert bool(jnp.all(amps.result == SUCCESS))
    # Amplitudes against the frequency-response oracle.
    ref = jv.steady_state(truss, omega, S, C, quantity=quantity)
    assert rel_err(amps.force_sin, S) <= 1e-12 and rel_err(amps.force_cos, C) <= 1e-12
    assert rel_err(amps.response_sin, ref.response_sin) <= 1e-8
    assert rel_err(amps.response_cos, ref.response_cos) <= 1e-8
    assert float(jnp.max(amps.stats["residual"])) <= 1e-8
    _check_both(truss, amps.record, tol=1e-6)


def test_residual_tells_how_steady(truss_records):
    truss, omega, _, _, records = truss_records
    # Keeping the sample at rest (settle = 0) leaves the start-up transient in the fit.
    early = jv.harmonic_amplitudes(records, omega, settle=0.0)
    late = jv.harmonic_amplitudes(records, omega, model=truss)
    assert float(jnp.min(early.stats["residual"])) > 1e3 * float(jnp.max(late.stats["residual"]))
    # Without the drift terms the rigid-body drift of the free-free truss spoils the fit.
    nodrift = jv.harmonic_amplitudes(records, omega, model=truss, detrend=None)
    assert float(jnp.min(nodrift.stats["residual"])) > 1e-3
    # Settling past the end of the record leaves nothing to fit: reported, not garbage.
    gone = jv.harmonic_amplitudes(records, omega, settle=1e6, throw=False)
    assert bool(jnp.all(gone.result == jv.RESULTS.not_enough_samples))
    rec = gone.record  # no raising here: the code is in `result`
    assert rec.omega.shape == omega.shape
    sol = jv.identify(rec, jv.ConfigurationSpace(), throw=False)
    assert sol.result != jv.RESULTS.successful
    with pytest.raises(jv.IdentificationError, match="amplitude fit failed for record"):
        jv.harmonic_amplitudes(records, omega, settle=1e6)
    with pytest.raises(Exception, match="Fewer samples"):  # inside jit: equinox's error
        jax.block_until_ready(
            eqx.filter_jit(lambda r: jv.harmonic_amplitudes(r, omega, settle=1e6).omega)(records)
        )


def test_single_record_and_errors(truss_records):
    truss, omega, S, C, records = truss_records
    one = jax.tree.map(lambda x: x[3], records)
    amp = jv.harmonic_amplitudes(one, omega[3], model=truss)
    assert amp.record.omega.shape == (1,) and amp.record.response_sin.shape == (1, 8)
    np.testing.assert_allclose(amp.force_sin, S[3], rtol=1e-12)
    # A list of K records is the same as the stacked records (and reuses its compilation).
    listed = [jax.tree.map(lambda x, k=k: x[k], records) for k in range(K)]
    amps = jv.harmonic_amplitudes(listed, omega, model=truss)
    np.testing.assert_allclose(amps.response_sin[3], amp.response_sin, rtol=1e-12)
    with pytest.raises(ValueError, match="coarsely"):
        jv.harmonic_amplitudes(one, 40.0, model=truss)
    with pytest.raises(ValueError, match="scalar"):
        jv.harmonic_amplitudes(one, omega[:2])
    with pytest.raises(ValueError, match="quantity"):
        jv.harmonic_amplitudes(one, omega[3], quantity="v")
    no_x = jv.TimeRecord(t=one.t, a=one.a, f=one.f, B=one.B)
    with pytest.raises(ValueError, match="lacks"):
        jv.harmonic_amplitudes(no_x, omega[3])


def test_jit_vmap_over_frequency_sets_and_noise():
    truss = jv.systems.plane_truss()
    S, C = jv.harmonic_forces(K, truss.r)
    paper, above = jnp.asarray(PAPER_OMEGA), jnp.asarray(BANDS[("plane_truss", "above")])

    @jax.jit
    @jax.vmap
    def errors(omega, key, sigma):
        rec = jv.steady_state(truss, omega, S, C)
        noise = sigma * jax.random.normal(key, rec.response_sin.shape)
        rec = eqx.tree_at(lambda r: r.response_sin, rec, rec.response_sin * (1 + noise))
        sol = jv.identify(rec, jv.ConfigurationSpace(), throw=False)
        return jnp.linalg.norm(sol.model.K - truss.K) / jnp.linalg.norm(truss.K), sol.result

    # One batch over frequency sets and noise realisations: two bands noise-free, then the
    # paper's band under 1e-4 relative noise with three keys.
    omegas = jnp.stack([paper, above, paper, paper, paper])
    keys = jax.random.split(jax.random.key(0), 5)
    sigmas = jnp.array([0.0, 0.0, 1e-4, 1e-4, 1e-4])
    e1, res = errors(omegas, keys, sigmas)
    e2, _ = errors(omegas, keys, sigmas)
    assert bool(jnp.all(res == SUCCESS))
    assert float(jnp.max(e1[:2])) <= EIGHT_DIGITS
    assert bool(jnp.all(e1[2:] > 1e-9)) and float(jnp.max(e1[2:])) < 0.1
    assert len(set(np.asarray(e1[2:]).tolist())) == 3  # independent realisations
    np.testing.assert_array_equal(np.asarray(e1), np.asarray(e2))  # reproducible keys


def test_grad_matches_finite_differences():
    # Through steady_state and the state-space regression: exact data give M^-1 K exactly,
    # so d/dk of a weighted sum of the identified M^-1 K is known in closed form.
    omega = jnp.array([0.2, 0.5, 0.9, 1.3])
    S, C = jv.harmonic_forces(4, 2)
    D = jnp.array([[2.0, -1.0], [-1.0, 1.0]])
    weight = jnp.array([[1.0, -2.0], [0.5, 3.0]])

    @jax.jit
    def identified(k):
        model = jv.StructuralModel(M=jnp.diag(jnp.array([1.0, 2.0])), C=0.1 * D, K=k * D)
        sol = jv.identify(jv.steady_state(model, omega, S, C), jv.StateSpace(), throw=False)
        return jnp.sum(sol.model.MinvK * weight)

    g = jax.grad(identified)(3.0)
    h = 1e-4
    fd = (identified(3.0 + h) - identified(3.0 - h)) / (2 * h)
    exact = float(jnp.sum(jnp.diag(jnp.array([1.0, 0.5])) @ D * weight))
    assert abs(float(g) - float(fd)) <= 1e-7 * abs(exact)
    assert abs(float(g) - exact) <= 1e-8 * abs(exact)

    # Through the amplitude fit: the amplitudes are linear in the record.
    t = jnp.linspace(0.0, 20.0, 201)
    f = jnp.stack([jnp.sin(0.7 * t + 0.3)], axis=1)

    def amp(scale):
        rec = jv.TimeRecord(t=t, x=scale * jnp.cos(0.7 * t)[:, None], f=f)
        return jv.harmonic_amplitudes(rec, 0.7).response_cos[0]

    assert abs(float(jax.grad(amp)(2.0)) - 1.0) <= 1e-10
