"""OutputError with a continuous excitation: the zero-order-hold path's bias against the
diffrax path (`OutputError(excitation=..., simulator=Diffrax())`) on exact data.

The 3-DOF chain of the tests (m = 1, 1.5, 0.8; k = 40, 30, 25; c = 0.3, 0.8, 0.2), a
swept sine 1 -> 12 rad/s over 15 s at the tip (through all three modes), exact
accelerations at every DOF simulated by diffrax (`simulate(..., simulator=Diffrax())`),
sample intervals dt = 0.1, 0.05, 0.025 s. Both fits start from the same model, every
matrix 10 % off. Reported: the relative Frobenius error of M^-1 K and the worst relative
eigenvalue error of each path, and CPU seconds per fit after compilation (median of
`repeats` calls of the jitted `identify`; the first call, which compiles, is not
counted). Run: `python bench_oe_excitation.py [repeats]` (or `--quick`).
"""

import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxvib as jv  # noqa: E402

DURATION = 15.0


def _chain():
    return jv.systems.spring_mass_chain(
        3, m=[1.0, 1.5, 0.8], k=[40.0, 30.0, 25.0], c=[0.3, 0.8, 0.2], B=np.eye(3)[:, 2:]
    )


def _errors(sol, truth):
    got, want = np.asarray(sol.model.eigenvalues()), np.asarray(truth.eigenvalues())
    mk = float(np.linalg.norm(sol.model.MinvK - truth.MinvK) / np.linalg.norm(truth.MinvK))
    return mk, float(np.max(np.abs(got - want) / np.abs(want)))


def _result(sol):
    code = int(sol.result._value)
    return "successful" if code == 0 else f"failed (code {code})"


def _timed(rec, oe, repeats):
    sol = jv.identify(rec, oe, throw=False)
    jax.block_until_ready(sol.model)
    cpu = []
    for _ in range(repeats):
        c0 = time.process_time()
        jax.block_until_ready(jv.identify(rec, oe, throw=False).model)
        cpu.append(time.process_time() - c0)
    return sol, float(np.median(cpu))


def comparison(dts=(0.1, 0.05, 0.025), repeats: int = 3) -> str:
    model = _chain()
    truth = jv.StateSpaceModel.from_structural(model)
    start = jv.StateSpaceModel(truth.MinvK * 1.1, truth.MinvC * 0.9, truth.D1 * 1.1)
    exc = jv.SweptSine(1.0, 1.0, 12.0, DURATION)
    rows = [
        "| dt (s) | samples | path | M^-1K rel. error | worst rel. eigenvalue error | "
        "CPU s per fit | iterations | result |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for dt in dts:
        ts = jnp.arange(int(round(DURATION / dt))) * dt
        full = jv.simulate(model, exc, ts, simulator=jv.Diffrax())
        rec = jv.TimeRecord(t=full.t, a=full.a, f=full.f, B=full.B)
        for name, oe in (
            ("zero-order hold of f", jv.OutputError(initial=start)),
            ("diffrax, excitation=", jv.OutputError(initial=start, excitation=exc)),
        ):
            sol, cpu = _timed(rec, oe, repeats)
            mk, ev = _errors(sol, truth)
            rows.append(
                f"| {dt} | {ts.size} | {name} | {mk:.2e} | {ev:.2e} | {cpu:.3f} | "
                f"{int(sol.stats['iterations'])} | {_result(sol)} |"
            )
            print(rows[-1], flush=True)
    return "\n".join(rows)


def main(quick: bool = False) -> str:
    table = comparison(dts=(0.1, 0.05) if quick else (0.1, 0.05, 0.025), repeats=1 if quick else 3)
    return (
        "## Output error with a continuous excitation (bench_oe_excitation.py)\n\n"
        "3-DOF chain, swept sine 1 -> 12 rad/s over 15 s at the tip, exact accelerations at "
        "every DOF by diffrax, both fits from the same 10 %-off start; CPU s per fit after "
        "compilation.\n\n" + table + "\n"
    )


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)
    if "--quick" in sys.argv:
        print(main(quick=True))
    else:
        print(comparison(repeats=int(sys.argv[1]) if len(sys.argv) > 1 else 3))
