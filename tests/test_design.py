"""design_excitation: gradients, criteria against independent evaluations, and designs that
beat the standard excitations on the Cramér-Rao bound at equal force RMS."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvib as jv

SIGMA = np.array([2e-3, 3e-3, 1e-3])  # absolute acceleration noise std per channel
M_SAMPLES, DT = 200, 0.05
TS = jnp.arange(M_SAMPLES) * DT
T = M_SAMPLES * DT
OMEGAS = 2 * jnp.pi * jnp.arange(1, 21) / T  # harmonics of the record, up to 12.6 rad/s


def _chain():
    # As tests/test_cramer_rao.py: non-proportionally damped 3-DOF chain, force on mass 3;
    # modes at 2.5, 6.8 and 9.2 rad/s.
    return jv.systems.spring_mass_chain(
        3, m=[1.0, 1.5, 0.8], k=[40.0, 30.0, 25.0], c=[0.3, 0.8, 0.2], B=np.eye(3)[:, 2:]
    )


def _criterion(params, family, criterion, model=None):
    return jv.excitation_criterion(
        _chain() if model is None else model,
        family.excitation(params),
        TS,
        noise=SIGMA,
        criterion=criterion,
        constraint=jv.ForceRMS(1.0),
    )


@pytest.mark.parametrize(
    "criterion",
    [
        # the first case compiles the shared path: ~35 s on the loaded 2-core machine
        pytest.param(jv.AOptimal(), marks=pytest.mark.slow),
        jv.DOptimal(),
        jv.EOptimal(("frequencies",)),
        jv.AOptimal("MinvK"),
    ],
    ids=["A", "D", "E", "A-MinvK"],
)
def test_gradient_matches_finite_differences(criterion):
    fam = jv.MultisineFamily(OMEGAS)
    params = fam.init(jax.random.key(1))
    g = jax.grad(_criterion)(params, fam, criterion)
    rng = np.random.default_rng(2)
    direction = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape)), params)
    h = 1e-5
    plus = jax.tree.map(lambda a, d: a + h * d, params, direction)
    minus = jax.tree.map(lambda a, d: a - h * d, params, direction)
    fd = (_criterion(plus, fam, criterion) - _criterion(minus, fam, criterion)) / (2 * h)
    pairs = zip(jax.tree.leaves(g), jax.tree.leaves(direction), strict=True)
    ad = sum(jnp.vdot(a, d) for a, d in pairs)
    assert float(ad) == pytest.approx(float(fd), rel=1e-5)
    assert abs(float(ad)) > 0


@pytest.mark.slow  # ~36 s on the loaded 2-core machine
def test_criteria_against_the_bound():
    """D = -log det F and A = sum of squared relative standard errors of cramer_rao."""
    model = _chain()
    fam = jv.MultisineFamily(OMEGAS)
    exc = fam.excitation(fam.schroeder())
    u = exc.sample(TS + DT / 2)
    u = u / np.sqrt(np.mean(np.asarray(u) ** 2))
    crb = jv.cramer_rao(model, u, TS, noise=SIGMA)
    sign, logdet = np.linalg.slogdet(np.asarray(crb.fisher))
    assert sign > 0
    d = jv.excitation_criterion(
        model, exc, TS, noise=SIGMA, criterion=jv.DOptimal(), constraint=jv.ForceRMS(1.0)
    )
    assert float(d) == pytest.approx(-logdet, rel=1e-9)
    a = jv.excitation_criterion(model, exc, TS, noise=SIGMA, constraint=jv.ForceRMS(1.0))
    expect = np.sum((crb.frequency_std / crb.frequencies) ** 2) + np.sum(
        (crb.damping_std / crb.damping_ratios) ** 2
    )
    assert float(a) == pytest.approx(float(expect), rel=1e-9)
    # Absolute noise: twice the force RMS halves every standard error.
    a2 = jv.excitation_criterion(model, exc, TS, noise=SIGMA, constraint=jv.ForceRMS(2.0))
    assert float(a2) == pytest.approx(float(a) / 4, rel=1e-9)


def _standard_excitations():
    key = jax.random.key(7)
    fam = jv.MultisineFamily(OMEGAS)
    return {
        "bang-bang 1 rad/s": jv.BangBang([1.0], 1.0),
        "bang-bang 2.5 rad/s": jv.BangBang([1.0], 2.5),
        "swept sine 0.5-12.6 rad/s": jv.SweptSine([1.0], 0.5, 12.6, T),
        "random": np.asarray(jax.random.normal(key, (M_SAMPLES, 1))),
        "Schroeder multisine": fam.excitation(fam.schroeder()),
    }


@pytest.mark.slow  # ~35 s on the loaded 2-core machine
def test_designed_excitation_beats_the_standard_ones_on_the_bound():
    model = _chain()
    fam = jv.MultisineFamily(OMEGAS)
    design = jv.design_excitation(
        model,
        TS,
        fam,
        noise=SIGMA,
        constraint=jv.ForceRMS(1.0),
        starts=2,
        key=jax.random.key(0),
        init=fam.schroeder(),
        max_steps=60,
    )
    # The constraint holds exactly for the returned excitation's held samples.
    u = design.excitation.sample(TS + DT / 2)
    assert float(jnp.sqrt(jnp.mean(u**2))) == pytest.approx(1.0, rel=1e-12)
    value = jv.excitation_criterion(model, design.excitation, TS, noise=SIGMA)
    assert float(value) == pytest.approx(float(design.value), rel=1e-9)
    assert design.start_values.shape == (3,)
    assert float(design.value) == pytest.approx(float(jnp.min(design.start_values)))
    assert np.all(np.asarray(design.start_values) <= np.asarray(design.stats["initial_values"]))
    for name, exc in _standard_excitations().items():
        other = jv.excitation_criterion(model, exc, TS, noise=SIGMA, constraint=jv.ForceRMS(1.0))
        assert float(design.value) < 0.9 * float(other), name


def test_constraints_scale_exactly():
    u = jnp.asarray(np.random.default_rng(0).normal(size=(50, 2)))
    s = jv.ForceRMS(jnp.array([1.0, 3.0])).scale(u)
    rms = np.sqrt(np.mean((u * s[None, :]) ** 2, axis=0))
    np.testing.assert_allclose(rms, [1.0, 3.0], rtol=1e-12)
    s = jv.ForcePeak(2.0).scale(u)
    np.testing.assert_allclose(np.max(np.abs(u * s[None, :]), axis=0), [2.0, 2.0], rtol=1e-12)
    s = jv.TotalPower(5.0).scale(u)
    power = jnp.sum(jnp.mean((u * s[None, :]) ** 2, axis=0))
    assert float(power) == pytest.approx(5.0, rel=1e-12)


def test_robust_criterion_is_the_mean_over_prior_models():
    fam = jv.MultisineFamily(OMEGAS)
    params = fam.schroeder()
    stiff = jv.systems.spring_mass_chain(
        3, m=[1.0, 1.5, 0.8], k=[44.0, 33.0, 27.5], c=[0.3, 0.8, 0.2], B=np.eye(3)[:, 2:]
    )
    both = _criterion(params, fam, jv.AOptimal(), model=[_chain(), stiff])
    one = _criterion(params, fam, jv.AOptimal())
    two = _criterion(params, fam, jv.AOptimal(), model=stiff)
    assert float(both) == pytest.approx((float(one) + float(two)) / 2, rel=1e-10)


def test_bad_arguments():
    model = _chain()
    fam = jv.MultisineFamily(OMEGAS)
    with pytest.raises(TypeError, match="`family`"):
        jv.design_excitation(model, TS, "multisine", noise=SIGMA, key=jax.random.key(0))
    with pytest.raises(ValueError, match="`starts`"):
        jv.design_excitation(model, TS, fam, noise=SIGMA, starts=0, key=jax.random.key(0))
    with pytest.raises(ValueError, match="Unknown quantity 'K'"):
        jv.excitation_criterion(
            model, fam.excitation(fam.schroeder()), TS, noise=SIGMA, criterion=jv.AOptimal("K")
        )
    with pytest.raises(ValueError, match="`rms`"):
        jv.ForceRMS(-1.0)
    with pytest.raises(ValueError, match="`omegas`"):
        jv.MultisineFamily([-1.0, 2.0])


@pytest.mark.slow  # 3 x 32 OutputError fits, one program: 49 s CPU (77 s with one per force)
def test_monte_carlo_output_error_confirms_the_designed_excitation():
    """OutputError on noisy records: the designed multisine's mean squared relative errors
    of the natural frequencies and damping ratios are below those of a random force and of
    the Schroeder multisine (beyond the Monte Carlo standard errors), and near the bound."""
    model = _chain()
    fam = jv.MultisineFamily(OMEGAS)
    design = jv.design_excitation(
        model,
        TS,
        fam,
        noise=SIGMA,
        starts=1,
        key=jax.random.key(0),
        init=fam.schroeder(),
        max_steps=60,
    )
    rms1 = jv.ForceRMS(1.0)
    candidates = {
        "designed": design.excitation.sample(TS + DT / 2),
        "random": _standard_excitations()["random"],
        "Schroeder": fam.excitation(fam.schroeder()).sample(TS + DT / 2),
    }
    # The bound's quantities: per complex pair |lambda| and -Re(lambda)/|lambda|.
    lam0 = model.eigenvalues()[1::2]
    w0, z0 = jnp.abs(lam0), -lam0.real / jnp.abs(lam0)
    trials = 32
    keys = jax.random.split(jax.random.key(11), trials)

    # One program for the three excitations (compiled once: the force is an argument).
    @jax.jit
    def run(u):
        clean = jv.simulate(
            model, jv.Sampled(TS, u, interpolation="zoh"), TS, simulator=jv.ZeroOrderHold()
        )

        @jax.vmap
        def trial(key):
            a = clean.a + jnp.asarray(SIGMA)[None, :] * jax.random.normal(key, clean.a.shape)
            rec = jv.TimeRecord(TS, a=a, f=u, B=model.B)
            sol = jv.identify(rec, jv.OutputError(noise=SIGMA), throw=False)
            lam = sol.model.eigenvalues()[1::2]
            w, z = jnp.abs(lam), -lam.real / jnp.abs(lam)
            return sol.result._value, jnp.sum((w / w0 - 1) ** 2) + jnp.sum((z / z0 - 1) ** 2)

        return trial(keys)

    mc, mc_se, bound = {}, {}, {}
    for name, u in candidates.items():
        u = jnp.asarray(u)
        u = u * rms1.scale(u)[None, :]
        bound[name] = float(jv.excitation_criterion(model, u, TS, noise=SIGMA))
        codes, sq = run(u)
        assert np.all(np.asarray(codes) == jv.RESULTS.successful._value), name
        sq = np.asarray(sq)
        mc[name], mc_se[name] = sq.mean(), sq.std(ddof=1) / np.sqrt(trials)
        # An efficient estimator at this low noise: the Monte Carlo mean is at the bound.
        assert abs(mc[name] - bound[name]) < 3 * mc_se[name] + 0.1 * bound[name], (name, mc, bound)
    for name in ("random", "Schroeder"):
        gap = mc[name] - mc["designed"]
        assert gap > 2 * np.hypot(mc_se[name], mc_se["designed"]), (name, mc, mc_se)


@pytest.mark.slow  # two designs, each compiled: ~110 s on the loaded 2-core machine
def test_robust_design_over_prior_models():
    """The design over two plausible chains lowers the mean criterion from its start and
    reports it exactly; a D-optimal design runs through the same vmapped path."""
    stiff = jv.systems.spring_mass_chain(
        3, m=[1.0, 1.5, 0.8], k=[44.0, 33.0, 27.5], c=[0.3, 0.8, 0.2], B=np.eye(3)[:, 2:]
    )
    prior = [_chain(), stiff]
    fam = jv.MultisineFamily(OMEGAS)
    for criterion in (jv.AOptimal(), jv.DOptimal()):
        design = jv.design_excitation(
            prior,
            TS,
            fam,
            noise=SIGMA,
            criterion=criterion,
            starts=1,
            key=jax.random.key(3),
            max_steps=15,
        )
        mean = jv.excitation_criterion(
            prior, design.excitation, TS, noise=SIGMA, criterion=criterion
        )
        assert float(mean) == pytest.approx(float(design.value), rel=1e-9)
        assert float(design.value) < float(design.stats["initial_values"][0])


def test_swept_sine_family_gradient_matches_finite_differences():
    fam = jv.SweptSineFamily((0.5, 12.6), T)
    params = {"ends": jnp.array([[-0.4], [0.7]]), "phases": jnp.array([0.3])}
    exc = fam.excitation(params)
    assert 0.5 < float(exc.omega0[0]) < float(exc.omega1[0]) < 12.6
    g = jax.grad(_criterion)(params, fam, jv.AOptimal())
    h = 1e-5
    for leaf, idx in (("ends", (0, 0)), ("ends", (1, 0)), ("phases", (0,))):
        plus = {**params, leaf: params[leaf].at[idx].add(h)}
        minus = {**params, leaf: params[leaf].at[idx].add(-h)}
        fd = (_criterion(plus, fam, jv.AOptimal()) - _criterion(minus, fam, jv.AOptimal())) / (
            2 * h
        )
        assert float(g[leaf][idx]) == pytest.approx(float(fd), rel=1e-5), (leaf, idx)


# ------------------------------------------------------------------ bang-bang family


def test_bang_bang_family_gradient_matches_finite_differences():
    """The gradient flows through the tanh relaxation (beta = 10) of the switching force."""
    fam = jv.BangBangFamily((0.5, 12.6))
    params = fam.params_of(3.1, 0.4)
    relaxed = fam.excitation(params)
    hard = fam.applied(params)
    assert isinstance(hard, jv.BangBang)
    assert float(hard.omega[0]) == pytest.approx(3.1, rel=1e-12)
    # Away from the switches the relaxation is the hard force to 1e-4.
    t = TS + DT / 2
    s = np.abs(np.sin(3.1 * np.asarray(t) + 0.4))
    diff = np.abs(np.asarray(relaxed.sample(t) - hard.sample(t)))[:, 0]
    assert np.all(diff[s >= 0.5] < 1e-4)
    g = jax.grad(_criterion)(params, fam, jv.AOptimal())
    h = 1e-6
    for leaf in ("omegas", "phases"):
        plus = {**params, leaf: params[leaf] + h}
        minus = {**params, leaf: params[leaf] - h}
        fd = (_criterion(plus, fam, jv.AOptimal()) - _criterion(minus, fam, jv.AOptimal())) / (
            2 * h
        )
        assert float(g[leaf][0]) == pytest.approx(float(fd), rel=1e-5), leaf
        assert abs(float(fd)) > 0


@pytest.mark.slow  # one design compiled: 53 s on the loaded 2-core machine
def test_designed_bang_bang_beats_the_plain_bang_bang():
    """Switching frequency and phase designed (starts vmapped, one start at the plain
    1 rad/s square wave): the hard bang-bang it returns has 1 N RMS (= its peak) and a lower
    bound than the plain bang-bang at 1 and at 2.5 rad/s at the same RMS."""
    model = _chain()
    fam = jv.BangBangFamily((0.5, 12.6))
    design = jv.design_excitation(
        model,
        TS,
        fam,
        noise=SIGMA,
        constraint=jv.ForceRMS(1.0),
        starts=3,
        key=jax.random.key(5),
        init=fam.params_of(1.0),
        max_steps=40,
    )
    exc = design.excitation
    assert isinstance(exc, jv.BangBang)
    u = np.asarray(exc.sample(TS + DT / 2))
    np.testing.assert_allclose(np.abs(u), 1.0, rtol=1e-12)  # hard: every sample is +-1 N
    value = jv.excitation_criterion(model, exc, TS, noise=SIGMA)
    assert float(value) == pytest.approx(float(design.value), rel=1e-9)
    assert np.all(np.asarray(design.start_values) <= np.asarray(design.stats["initial_values"]))
    for w in (1.0, 2.5):
        plain = jv.excitation_criterion(
            model, jv.BangBang([1.0], w), TS, noise=SIGMA, constraint=jv.ForceRMS(1.0)
        )
        assert float(design.value) < 0.5 * float(plain), w


# --------------------------------------------------------------------------- truss
# The paper's free-free truss (three rigid-body modes, the triple 0.8485 rad/s mode) as a
# parametrised model: 5 bar stiffnesses, 8 lumped masses, 5 bar dashpots. Forces at u3
# (x of node 3) and v2 (y of node 2), accelerations at all 8 DOFs; the test starts at rest.
TRUSS_B = np.eye(8)[:, [4, 3]]
TRUSS_M, TRUSS_DT = 64, 1.0
TRUSS_TS = jnp.arange(TRUSS_M) * TRUSS_DT
TRUSS_T = TRUSS_M * TRUSS_DT
TRUSS_SIGMA = 1e-3 * np.ones(8)
TRUSS_CRITERION = jv.AOptimal("parameters")


def _truss_criterion(model, exc):
    return float(
        jv.excitation_criterion(
            model,
            exc,
            TRUSS_TS,
            noise=TRUSS_SIGMA,
            criterion=TRUSS_CRITERION,
            constraint=jv.ForceRMS(1.0),
            initial_state="known",
        )
    )


def _truss_standard():
    fam = jv.MultisineFamily(2 * jnp.pi * jnp.arange(1, 13) / TRUSS_T, channels=2)
    return {
        "bang-bang 0.2 rad/s": jv.BangBang([1.0, 1.0], 0.2, [0.0, 1.0]),
        "bang-bang 0.6, 0.7 rad/s": jv.BangBang([1.0, 1.0], [0.6, 0.7]),
        "swept sine 0.05-1.2 rad/s": jv.SweptSine([1.0, 1.0], 0.05, 1.2, TRUSS_T, [0.0, 1.0]),
        "random": np.asarray(jax.random.normal(jax.random.key(7), (TRUSS_M, 2))),
        "Schroeder multisine": fam.excitation(fam.schroeder()),
    }


@pytest.fixture(scope="module")
def truss_design():
    truss = jv.parametrised_truss(B=TRUSS_B)
    fam = jv.MultisineFamily(2 * jnp.pi * jnp.arange(1, 13) / TRUSS_T, channels=2)
    design = jv.design_excitation(
        truss,
        TRUSS_TS,
        fam,
        noise=TRUSS_SIGMA,
        criterion=TRUSS_CRITERION,
        constraint=jv.ForceRMS(1.0),
        initial_state="known",
        starts=1,
        key=jax.random.key(0),
        init=fam.schroeder(),
        max_steps=30,
    )
    return truss, design


def test_truss_parameter_criterion_is_the_summed_relative_bound(truss_design):
    """A-optimal on the physical parameters = sum of (std / nominal)^2 of cramer_rao, and
    finite although three eigenvalues are zero and three coincide (no eigen-derivatives)."""
    truss, _ = truss_design
    exc = _truss_standard()["Schroeder multisine"]
    u = exc.sample(TRUSS_TS + TRUSS_DT / 2)
    u = u * jv.ForceRMS(1.0).scale(u)[None, :]
    std = jax.jit(
        lambda u: jv.cramer_rao(truss, u, TRUSS_TS, noise=TRUSS_SIGMA, initial_state="known").std
    )(u)
    expect = np.sum((np.asarray(std[:18]) / np.asarray(truss.theta)) ** 2)
    assert np.isfinite(expect) and expect > 0
    assert _truss_criterion(truss, exc) == pytest.approx(float(expect), rel=1e-9)
    with pytest.raises(ValueError, match="'parameters' needs a parametrised model"):
        jv.excitation_criterion(_chain(), exc, TS, noise=SIGMA, criterion=jv.AOptimal("parameters"))


def test_truss_design_beats_the_standard_excitations(truss_design):
    truss, design = truss_design
    u = design.excitation.sample(TRUSS_TS + TRUSS_DT / 2)
    np.testing.assert_allclose(np.sqrt(np.mean(np.asarray(u) ** 2, axis=0)), 1.0, rtol=1e-12)
    assert _truss_criterion(truss, design.excitation) == pytest.approx(
        float(design.value), rel=1e-9
    )
    for name, exc in _truss_standard().items():
        assert float(design.value) < 0.5 * _truss_criterion(truss, exc), name


@pytest.mark.slow  # 3 x 16 OutputError fits in one compiled vmap: ~60 s on the loaded machine
def test_truss_monte_carlo_confirms_the_bound_ordering(truss_design):
    """OutputError on the parametrised truss from noisy accelerations: the summed squared
    relative parameter errors follow the bound's ordering (designed < Schroeder, random)
    beyond the Monte Carlo standard errors, each near its bound."""
    truss, design = truss_design
    model = truss.model(jnp.asarray(truss.theta))
    theta0 = jnp.asarray(truss.theta)
    std = _truss_standard()
    rms = jv.ForceRMS(1.0)
    names = ("designed", "Schroeder multisine", "random")
    us = []
    for name in names:
        exc = design.excitation if name == "designed" else std[name]
        u = jnp.asarray(exc.sample(TRUSS_TS + TRUSS_DT / 2) if hasattr(exc, "sample") else exc)
        us.append(u * rms.scale(u)[None, :])
    us = jnp.stack(us)
    bound = [_truss_criterion(truss, u) for u in us]
    trials = 16
    keys = jax.random.split(jax.random.key(11), trials)
    sigma = jnp.asarray(TRUSS_SIGMA)

    @jax.jit
    @jax.vmap
    def per_excitation(u):
        clean = jv.simulate(
            model,
            jv.Sampled(TRUSS_TS, u, interpolation="zoh"),
            TRUSS_TS,
            simulator=jv.ZeroOrderHold(),
        )

        @jax.vmap
        def trial(key):
            a = clean.a + sigma[None, :] * jax.random.normal(key, clean.a.shape)
            rec = jv.TimeRecord(TRUSS_TS, a=a, f=u, B=TRUSS_B)
            ident = jv.OutputError(structure=truss, noise=TRUSS_SIGMA, initial_state="zero")
            sol = jv.identify(rec, ident, throw=False)
            err = jnp.sum((sol.uncertainty.theta / theta0 - 1) ** 2)
            return sol.result._value, err

        return trial(keys)

    codes, sq = per_excitation(us)
    assert np.all(np.asarray(codes) == 0)
    sq = np.asarray(sq)
    mc, se = sq.mean(axis=1), sq.std(axis=1, ddof=1) / np.sqrt(trials)
    for i, name in enumerate(names):
        assert abs(mc[i] - bound[i]) < 3 * se[i] + 0.3 * bound[i], (name, mc, se, bound)
    for i in (1, 2):
        assert mc[i] - mc[0] > 2 * np.hypot(se[i], se[0]), (names[i], mc, se)


def test_bang_bang_family_bad_arguments():
    with pytest.raises(ValueError, match="positive low end"):
        jv.BangBangFamily((0.0, 2.0))
    with pytest.raises(ValueError, match="`beta`"):
        jv.BangBangFamily((0.1, 2.0), beta=0.0)
    with pytest.raises(ValueError, match="strictly inside the band"):
        jv.BangBangFamily((0.1, 2.0)).params_of(3.0)
