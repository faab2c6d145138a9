"""Excitation design (design_excitation): time to design and the ratio of bounds.

The chain of tests/test_design.py (3 DOF, non-proportional damping, modes at 2.5, 6.8 and
9.2 rad/s, one force at the tip, accelerations at all DOFs with absolute noise 1-3 mm/s^2),
a multisine on the record's harmonics up to 12.6 rad/s designed A-optimally (the summed
squared relative Cramér-Rao errors of the modal frequencies |lambda| and damping ratios)
and D-optimally, every force at 1 N RMS. Compared on the A-criterion: bang-bang at two
frequencies, a linear sweep over the band, white random and the Schroeder multisine on the
same grid. Ratio = standard / designed (above 1: the design's bound is lower).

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
    for name, exc in standard.items():
        v = crit(exc)
        lines.append(f"| {name} | {v:.3e} | {v / a_des:.2f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(main(quick=True))
