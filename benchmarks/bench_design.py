"""Excitation design (design_excitation): time to design and the ratio of bounds.

The chain of tests/test_design.py (3 DOF, non-proportional damping, modes at 2.5, 6.8 and
9.2 rad/s, one force at the tip, accelerations at all DOFs with absolute noise 1-3 mm/s^2),
a multisine on the record's harmonics up to 12.6 rad/s designed A-optimally (the summed
squared relative Cramér-Rao errors of the modal frequencies |lambda| and damping ratios)
and D-optimally, every force at 1 N RMS. Compared on the A-criterion: bang-bang at two
frequencies, a linear sweep over the band, white random and the Schroeder multisine on the
same grid. Ratio = standard / designed (above 1: the design's bound is lower). A designed
bang-bang (switching frequency and phase through the tanh relaxation, scored as the hard
square wave) against the plain bang-bang.

The paper's free-free plane truss (parametrised: 5 bar stiffnesses, 8 masses, 5 dashpots),
a candidate force at every DOF with 2 N^2 total mean-square force, accelerations at all
DOFs (1 mm/s^2 noise), a test from rest: A-optimal on the relative physical parameters (the
modal criteria are undefined with rigid-body zeros and the triple mode), a designed
multisine and a designed bang-bang against the standard excitations, and an OutputError
Monte Carlo of the designed and standard tests (summed squared relative parameter errors,
mean +- standard error against the bound).

Times: wall-clock and process CPU seconds of one `design_excitation` call including
compilation, and of a second call (compiled), on a shared 2-core CPU (other jobs' load
inflates wall time several-fold).
"""

import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxvib as jv  # noqa: E402

SIGMA = np.array([2e-3, 3e-3, 1e-3])
DT = 0.05


def _chain():
    return jv.systems.spring_mass_chain(
        3, m=[1.0, 1.5, 0.8], k=[40.0, 30.0, 25.0], c=[0.3, 0.8, 0.2], B=np.eye(3)[:, 2:]
    )


def _timed(fn):
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    jax.block_until_ready(out.value)
    return out, time.perf_counter() - w0, time.process_time() - c0


def _result(result) -> str:
    if result == jv.RESULTS.successful:
        return "successful"
    return str(result).split("<", 1)[-1].split(".", 1)[0] + " (the best point found is kept)"


def main(quick: bool = False) -> str:
    m = 200 if quick else 400
    starts = 2 if quick else 4
    steps = 60 if quick else 150
    ts = jnp.arange(m) * DT
    T = m * DT
    L = int(np.floor(12.6 * T / (2 * np.pi)))
    fam = jv.MultisineFamily(2 * jnp.pi * jnp.arange(1, L + 1) / T)
    model = _chain()
    rms = jv.ForceRMS(1.0)
    lines = [
        "## bench_design",
        "",
        f"3-DOF chain, {m} samples at dt = {DT} s, multisine on {L} harmonics, "
        f"{starts} random starts + the Schroeder start, BFGS up to {steps} steps, 1 N RMS.",
        "",
        "| criterion | first call wall / CPU s | second call wall / CPU s | BFGS steps "
        "(per start) | result |",
        "|---|---|---|---|---|",
    ]
    designs = {}
    for label, crit in (("A-optimal", jv.AOptimal()), ("D-optimal", jv.DOptimal())):

        def run(crit=crit):
            return jv.design_excitation(
                model,
                ts,
                fam,
                noise=SIGMA,
                criterion=crit,
                constraint=rms,
                starts=starts,
                key=jax.random.key(0),
                init=fam.schroeder(),
                max_steps=steps,
            )

        d, w1, c1 = _timed(run)
        _, w2, c2 = _timed(run)
        designs[label] = d
        lines.append(
            f"| {label} | {w1:.1f} / {c1:.1f} | {w2:.1f} / {c2:.1f} | "
            f"{np.asarray(d.stats['steps']).tolist()} | {_result(d.result)} |"
        )
    standard = {
        "bang-bang 1 rad/s": jv.BangBang([1.0], 1.0),
        "bang-bang 2.5 rad/s": jv.BangBang([1.0], 2.5),
        "swept sine 0.5-12.6 rad/s": jv.SweptSine([1.0], 0.5, 12.6, T),
        "white random": np.asarray(jax.random.normal(jax.random.key(7), (m, 1))),
        "Schroeder multisine": fam.excitation(fam.schroeder()),
    }
    bfam = jv.BangBangFamily((0.5, 12.6))

    def run_bb():
        return jv.design_excitation(
            model,
            ts,
            bfam,
            noise=SIGMA,
            constraint=rms,
            starts=starts,
            key=jax.random.key(0),
            init=bfam.params_of(1.0),
            max_steps=steps,
        )

    d, w1, c1 = _timed(run_bb)
    designs["bang-bang"] = d
    lines.append(
        f"| A-optimal bang-bang (switching frequency {float(d.excitation.omega[0]):.3f} rad/s, "
        f"phase {float(d.excitation.phases[0]):.3f}) | {w1:.1f} / {c1:.1f} | - | "
        f"{np.asarray(d.stats['steps']).tolist()} | {_result(d.result)} |"
    )
    crit = lambda e: float(jv.excitation_criterion(model, e, ts, noise=SIGMA, constraint=rms))
    a_des = crit(designs["A-optimal"].excitation)
    a_dopt = crit(designs["D-optimal"].excitation)
    lines += [
        "",
        "A-criterion (sum of squared relative CRB errors of |lambda| and zeta), and the ratio "
        "standard / A-designed:",
        "",
        "| excitation | A-criterion | ratio |",
        "|---|---|---|",
        f"| A-optimal design | {a_des:.3e} | 1 |",
        f"| D-optimal design | {a_dopt:.3e} | {a_dopt / a_des:.2f} |",
    ]
    a_bb = crit(designs["bang-bang"].excitation)
    lines.append(f"| A-optimal bang-bang (hard) | {a_bb:.3e} | {a_bb / a_des:.2f} |")
    for name, exc in standard.items():
        v = crit(exc)
        lines.append(f"| {name} | {v:.3e} | {v / a_des:.2f} |")
    lines += ["", *_truss(quick)]
    return "\n".join(lines)


def _truss(quick: bool) -> list[str]:
    truss = jv.parametrised_truss()
    m, dt = 64, 1.0
    ts = jnp.arange(m) * dt
    T = m * dt
    sigma = 1e-3 * np.ones(8)
    criterion = jv.AOptimal("parameters")
    power = jv.TotalPower(2.0)
    omegas = 2 * jnp.pi * jnp.arange(1, 13) / T
    fam = jv.MultisineFamily(omegas, channels=8)
    bfam = jv.BangBangFamily((0.05, 1.5), channels=8)
    phases = jnp.linspace(0.0, 2.0, 8)
    starts = 1 if quick else 3
    steps = 30 if quick else 100
    trials = 16 if quick else 64
    common = dict(noise=sigma, criterion=criterion, constraint=power, initial_state="known")
    lines = [
        f"Plane truss (parametrised, 18 parameters), {m} samples at dt = {dt} s, 8 force "
        f"channels at 2 N^2 total power, {starts} random start(s) + one fixed start, BFGS up "
        f"to {steps} steps; A-optimal on the relative physical parameters.",
        "",
        "| design | first call wall / CPU s | BFGS steps (per start) | result |",
        "|---|---|---|---|",
    ]
    runs = {
        "multisine (12 harmonics per channel)": lambda: jv.design_excitation(
            truss,
            ts,
            fam,
            **common,
            starts=starts,
            key=jax.random.key(0),
            init=fam.schroeder(),
            max_steps=steps,
        ),
        "bang-bang (switching frequency, phase per channel)": lambda: jv.design_excitation(
            truss,
            ts,
            bfam,
            **common,
            starts=starts,
            key=jax.random.key(0),
            init=bfam.params_of(0.2, phases),
            max_steps=steps,
        ),
    }
    designs = {}
    for name, run in runs.items():
        d, w1, c1 = _timed(run)
        designs[name] = d
        lines.append(
            f"| {name} | {w1:.1f} / {c1:.1f} | {np.asarray(d.stats['steps']).tolist()} | "
            f"{_result(d.result)} |"
        )
    tests = {
        "designed multisine": designs["multisine (12 harmonics per channel)"].excitation,
        "designed bang-bang": designs[
            "bang-bang (switching frequency, phase per channel)"
        ].excitation,
        "bang-bang 0.2 rad/s (paper-style)": jv.BangBang(jnp.ones(8), 0.2, phases),
        "swept sine 0.05-1.2 rad/s": jv.SweptSine(jnp.ones(8), 0.05, 1.2, T, phases),
        "white random": np.asarray(jax.random.normal(jax.random.key(7), (m, 8))),
        "Schroeder multisine": fam.excitation(fam.schroeder()),
    }
    us = []
    for exc in tests.values():
        u = jnp.asarray(exc.sample(ts + dt / 2) if hasattr(exc, "sample") else exc)
        us.append(u * power.scale(u)[None, :])
    us = jnp.stack(us)
    bounds = [float(jv.excitation_criterion(truss, u, ts, **common)) for u in us]
    model = truss.model(jnp.asarray(truss.theta))
    theta0 = jnp.asarray(truss.theta)
    keys = jax.random.split(jax.random.key(11), trials)

    @jax.jit
    @jax.vmap
    def study(u):
        clean = jv.simulate(
            model, jv.Sampled(ts, u, interpolation="zoh"), ts, simulator=jv.ZeroOrderHold()
        )

        @jax.vmap
        def trial(key):
            a = clean.a + jnp.asarray(sigma)[None, :] * jax.random.normal(key, clean.a.shape)
            rec = jv.TimeRecord(ts, a=a, f=u, B=model.B)
            ident = jv.OutputError(structure=truss, noise=sigma, initial_state="zero")
            sol = jv.identify(rec, ident, throw=False)
            err = jnp.sum((sol.uncertainty.theta / theta0 - 1) ** 2)
            return sol.result == jv.RESULTS.successful, err

        return trial(keys)

    w0, c0 = time.perf_counter(), time.process_time()
    ok, sq = jax.block_until_ready(study(us))
    w_mc, c_mc = time.perf_counter() - w0, time.process_time() - c0
    ok, sq = np.asarray(ok), np.asarray(sq)
    lines += [
        "",
        f"Bound and OutputError Monte Carlo ({trials} noisy records per test, one jitted vmap "
        f"of {len(tests) * trials} fits: {w_mc:.0f} s wall / {c_mc:.0f} s CPU including "
        "compilation); ratio = bound / designed multisine's bound:",
        "",
        "| excitation | A-bound | ratio | Monte Carlo mean +- s.e. | MC / bound | fits successful |",
        "|---|---|---|---|---|---|",
    ]
    for i, name in enumerate(tests):
        good = ok[i]
        mc = sq[i][good].mean()
        se = sq[i][good].std(ddof=1) / np.sqrt(good.sum())
        lines.append(
            f"| {name} | {bounds[i]:.3e} | {bounds[i] / bounds[0]:.1f} | {mc:.3e} +- {se:.1e} "
            f"| {mc / bounds[i]:.2f} | {good.sum()}/{trials} |"
        )
    return lines


if __name__ == "__main__":
    print(main(quick=True))
