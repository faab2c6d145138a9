"""Property and fuzz tests (hypothesis): random structural models, excitations and records.

Invariants: exact data are recovered (or the result says they are not); `vmap` equals a
Python loop; gradients through simulate + identify are finite; every damaged record file
is a `RecordFileError` with CLI exit code 2; noisy rank-deficient data are never
`successful`.

Profiles: `ci` (default; fixed seed, bounded examples, the whole file well under a minute)
and `long` for local runs: `HYPOTHESIS_PROFILE=long python -m pytest -n 0 -p no:nbmake
tests/test_properties.py` (the README records what it tried and found).
"""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings, strategies as st

import jaxvib as jv
from helpers import rel_err, simulate_zoh
from jaxvib._cli import main

_COMMON = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("ci", max_examples=6, derandomize=True, **_COMMON)
settings.register_profile("long", max_examples=200, **_COMMON)
PROFILE = os.environ.get("HYPOTHESIS_PROFILE", "ci")
settings.load_profile(PROFILE)


def _examples(ci: int, **kw) -> settings:
    """`ci` examples in the CI profile; the long profile's count otherwise."""
    return settings(max_examples=ci, **kw) if PROFILE == "ci" else settings(**kw)


M_SAMPLES = 240  # one record length for every example: few compilations


# ------------------------------------------------------------------------- strategies
@st.composite
def structural_models(draw, n=st.integers(1, 3), spread=st.floats(1.0, 100.0)):
    """A random n-DOF model: M and K symmetric positive definite with rotated eigenbases,
    stiffness eigenvalues spread over [1, spread], non-proportional damping of 0.5-5 %."""
    n = draw(n)
    spread = draw(spread)
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))

    def spd(lo, hi):
        Q = np.linalg.qr(rng.normal(size=(n, n)))[0]
        return (Q * np.geomspace(lo, hi, n) * rng.uniform(0.9, 1.1, n)) @ Q.T

    M, K = spd(0.5, 2.0), spd(1.0, spread)
    Cr = spd(0.01, 0.05)
    C = 0.01 * M + 0.01 * K + 0.1 * (Cr + Cr.T) / 2
    return jv.StructuralModel(M, C, K)


@st.composite
def excitations(draw, model):
    """A multisine with independent random waveforms on every channel, over the band of
    the model's modes."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    L = 4  # one shape: one compilation
    wmax = float(np.max(model.natural_frequencies()))
    return jv.Multisine(
        rng.normal(size=(model.r, L)),
        np.sort(rng.uniform(0.05, 1.5, L)) * wmax,
        rng.uniform(0, 2 * np.pi, (model.r, L)),
    )


def grid(model):
    wmax = float(np.max(model.natural_frequencies()))
    dt = 2 * np.pi / wmax / 12  # 12 samples per period of the fastest mode
    return jnp.arange(M_SAMPLES) * dt


@st.composite
def records(draw, n=st.integers(1, 3)):
    model = draw(structural_models(n=n))
    exc = draw(excitations(model))
    return model, simulate_zoh(model, exc, grid(model))


# ------------------------------------------------------------------------- invariants
@_examples(6)
@given(records())
def test_exact_data_recovered_or_flagged(case):
    model, rec = case
    sol = jv.identify(rec, jv.ConfigurationSpace(), throw=False)
    ok = bool(sol.result == jv.RESULTS.successful)
    errs = {q: rel_err(getattr(sol.model, q), getattr(model, q)) for q in "MCK"}
    cond = float(sol.stats["condition_number"])
    # Never successful while wrong; and these well-posed problems do succeed.
    assert ok, (cond, errs)
    assert max(errs.values()) <= max(1e-8, 1e-15 * cond), (cond, errs)
    lam = np.asarray(sol.model.eigenvalues())
    np.testing.assert_allclose(lam, model.eigenvalues(), rtol=1e-7, atol=1e-9)


@_examples(4)
@given(records())
def test_state_space_exact_data_recovered(case):
    model, rec = case
    sol = jv.identify(rec, jv.StateSpace(), throw=False)
    assert bool(sol.result == jv.RESULTS.successful)
    ref = jv.StateSpaceModel.from_structural(model)
    for q in ("MinvK", "MinvC", "D1"):
        assert rel_err(getattr(sol.model, q), getattr(ref, q)) <= 1e-8, q


_NOISE = jv.GaussianNoise(relative=1e-3)


@jax.jit
def _noisy_fit(rec, key):
    sol = jv.identify(_NOISE(rec, key=key), jv.ConfigurationSpace(), throw=False)
    return sol.model.K, sol.result._value


_vmapped_fit = jax.jit(jax.vmap(_noisy_fit))


@_examples(3)
@given(st.data())
def test_vmap_equals_a_loop(data):
    model = data.draw(structural_models(n=st.just(2)))
    excs = [data.draw(excitations(model)) for _ in range(3)]
    ts = grid(model)
    recs = [simulate_zoh(model, e, ts) for e in excs]
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *recs)
    keys = jax.random.split(jax.random.key(data.draw(st.integers(0, 2**31 - 1))), 3)
    Kv, rv = _vmapped_fit(stacked, keys)
    for i, rec in enumerate(recs):
        Ki, ri = _noisy_fit(rec, keys[i])
        np.testing.assert_allclose(Kv[i], Ki, rtol=1e-10, atol=1e-12 * float(jnp.abs(Ki).max()))
        assert int(rv[i]) == int(ri)


def _identified(scale, model, amps, omegas, ts):
    m = jv.StructuralModel(model.M, model.C, scale * model.K, check=False)
    rec = jv.simulate(m, jv.Multisine(amps, omegas), ts, simulator=jv.ZeroOrderHold())
    return jv.identify(rec, jv.ConfigurationSpace(), throw=False).model


_sum_K = lambda *a: jnp.sum(_identified(*a).K)  # noqa: E731
_sum_w2 = lambda *a: jnp.sum(_identified(*a).eigenvalues().imag ** 2)  # noqa: E731
_grads = jax.jit(lambda *a: (jax.grad(_sum_K)(*a), jax.grad(_sum_w2)(*a)))
_sum_w2_jit = jax.jit(_sum_w2)


@_examples(3)
@given(structural_models(n=st.just(2)), st.integers(0, 2**31 - 1))
def test_grad_through_simulate_and_identify_is_finite(model, seed):
    rng = np.random.default_rng(seed)
    amps = jnp.asarray(rng.normal(size=(2, 4)))
    wmax = float(np.max(model.natural_frequencies()))
    omegas = jnp.asarray(np.sort(rng.uniform(0.05, 1.5, 4)) * wmax)
    args = (model, amps, omegas, grid(model))
    gK, gw = (float(g) for g in _grads(1.0, *args))
    # Exact data: K_hat(s) = s K, so d sum(K_hat)/ds = sum(K) (a closed form).
    assert np.isfinite(gK) and gK == pytest.approx(float(jnp.sum(model.K)), rel=1e-6)
    # Through the eigenvalues: finite and equal to a central difference.
    h = 1e-5
    fd = (float(_sum_w2_jit(1.0 + h, *args)) - float(_sum_w2_jit(1.0 - h, *args))) / (2 * h)
    assert np.isfinite(gw) and gw == pytest.approx(fd, rel=1e-5)


# --------------------------------------------------------------------- file fuzzing
def _good_npz(tmp_path):
    t = np.linspace(0.0, 4.0, 41)
    x = np.sin(np.outer(t, [1.0, 2.0]))
    p = tmp_path / "good.npz"
    np.savez(p, t=t, x=x, v=x, a=x, f=x)
    return p


@_examples(25)
@given(st.floats(0.0, 0.999), st.sampled_from([".npz", ".csv"]))
def test_every_truncated_file_is_exit_code_2(tmp_path_factory, frac, ext):
    tmp = tmp_path_factory.mktemp("trunc")
    good = _good_npz(tmp)
    if ext == ".csv":
        rec = jv.load_record(good)
        good = tmp / "good.csv"
        jv.save_record(good, rec)
    raw = good.read_bytes()
    cut = int(frac * len(raw))
    p = tmp / f"cut{ext}"
    p.write_bytes(raw[:cut])
    if ext == ".csv":
        # A CSV cut at a row boundary is a shorter valid record; anything else is damaged.
        try:
            jv.load_record(p)
        except jv.RecordFileError:
            assert main(["identify", str(p), "--method", "configuration-space"]) == 2
        return
    with pytest.raises(jv.RecordFileError):
        jv.load_record(p)
    assert main(["identify", str(p), "--method", "configuration-space"]) == 2


@_examples(25)
@given(st.binary(max_size=400), st.sampled_from([".npz", ".csv"]))
def test_random_bytes_are_a_record_file_error(tmp_path_factory, raw, ext):
    p = tmp_path_factory.mktemp("junk") / f"junk{ext}"
    p.write_bytes(raw)
    with pytest.raises(jv.RecordFileError):
        jv.load_record(p)


@_examples(25)
@given(st.data())
def test_flipped_bytes_never_escape_as_tracebacks(tmp_path_factory, data):
    tmp = tmp_path_factory.mktemp("flip")
    raw = bytearray(_good_npz(tmp).read_bytes())
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] = data.draw(st.integers(0, 255))
    p = tmp / "flip.npz"
    p.write_bytes(bytes(raw))
    try:
        jv.load_record(p)
    except jv.RecordFileError:
        pass  # damaged: fine; anything else escapes and fails the test


# ------------------------------------------------------------ noisy rank deficiency
@_examples(3, phases=(Phase.explicit, Phase.generate))
@given(structural_models(n=st.just(3)), st.integers(0, 2**31 - 1))
def test_noisy_rank_deficient_data_never_successful(model, seed):
    one_force = jv.StructuralModel(model.M, model.C, model.K, B=np.eye(3)[:, :1], check=False)
    rng = np.random.default_rng(seed)
    wmax = float(np.max(model.natural_frequencies()))
    exc = jv.Multisine(
        jnp.asarray(rng.normal(size=(1, 4))), jnp.asarray(np.sort(rng.uniform(0.1, 1.5, 4)) * wmax)
    )
    rec = simulate_zoh(one_force, exc, grid(model))
    noisy = jv.GaussianNoise(relative=1e-8)(rec, key=jax.random.key(seed))
    sol = jv.identify(noisy, jv.ConfigurationSpace(), throw=False)
    assert not bool(sol.result == jv.RESULTS.successful)
