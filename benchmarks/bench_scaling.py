"""Scaling of configuration-space identification: time and peak memory versus the number
of DOFs n (spring-mass chain, 8 to 1000 DOF) and versus the record length m.

Data are cheap and exact: random displacements, velocities and forces with the
accelerations from the equation of motion, so every row satisfies Eq. (2) exactly (the
algebra of identification does not care whether the rows come from one trajectory). Each
size runs in a fresh subprocess, so the peak resident memory is that size's own.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

SRC = str(Path(__file__).resolve().parents[1] / "src")

CODE = """
import json, resource, sys, time
import jax, jax.numpy as jnp, numpy as np, jaxvib as jv
n, m = int(sys.argv[1]), int(sys.argv[2])
model = jv.systems.spring_mass_chain(n)
rng = np.random.default_rng(0)
x, v, f = rng.standard_normal((m, n)), rng.standard_normal((m, n)), rng.standard_normal((m, n))
M, C, K = (np.asarray(getattr(model, k)) for k in "MCK")
a = np.linalg.solve(M, (f - v @ C.T - x @ K.T).T).T
rec = jv.TimeRecord(t=np.arange(m) * 0.1, x=x, v=v, a=a, f=f)
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
fn = jax.jit(lambda r: jv.identify(r, jv.ConfigurationSpace(), throw=False))
t0 = time.perf_counter(); comp = fn.lower(rec).compile(); tc = time.perf_counter() - t0
t0 = time.perf_counter(); sol = comp(rec); jax.block_until_ready(sol); t = time.perf_counter() - t0
err = float(np.linalg.norm(np.asarray(sol.model.K) - K) / np.linalg.norm(K))
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"n": n, "m": m, "seconds": t, "compile": tc, "peak_mb": peak / 1024,
                  "data_mb": 4 * m * n * 8 / 2**20, "K_err": err, "ok": bool(sol.result == jv.RESULTS.successful)}))
"""


def _one(n, m):
    env = dict(os.environ, PYTHONPATH=SRC)
    out = subprocess.run(
        [sys.executable, "-c", CODE, str(n), str(m)],
        env=env,
        capture_output=True,
        text=True,
        timeout=3000,
    )
    if out.returncode:
        return {"n": n, "m": m, "error": out.stderr.strip().splitlines()[-1]}
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(quick: bool = False) -> str:
    ns = [8, 32, 128] if quick else [8, 16, 32, 64, 128, 256, 512, 1000]
    ms = [1000, 4000, 16000] if quick else [1000, 4000, 16000, 64000, 256000]
    lines = [
        "## Identification scaling (bench_scaling.py)",
        "",
        "Configuration-space identification (column-scaled SVD through lineax, 3n unknowns "
        "per equation) on two CPU cores; one subprocess per size; time of one jitted call "
        "after compilation; peak = the process's peak resident memory (includes JAX itself, "
        "~0.3-0.5 GB).",
        "",
        "| n (DOF) | m (samples) | unknowns 3n x n | time | compile | peak memory | data x, v, a, f | rel. error of K |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]

    def row(r):
        if "error" in r:
            return f"| {r['n']} | {r['m']} | | failed: {r['error'][:80]} | | | | |"
        return (
            f"| {r['n']} | {r['m']} | {3 * r['n']} x {r['n']} | {r['seconds']:.3g} s | "
            f"{r['compile']:.1f} s | {r['peak_mb']:,.0f} MB | {r['data_mb']:,.1f} MB | {r['K_err']:.1e} |"
        )

    for n in ns:
        lines.append(row(_one(n, max(2001, 4 * n))))
    lines += [
        "",
        "Versus record length (n = 8):",
        "",
        "| n (DOF) | m (samples) | unknowns 3n x n | time | compile | peak memory | data x, v, a, f | rel. error of K |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for m in ms:
        lines.append(row(_one(8, m)))
    lines += [
        "",
        "The paper expected n < 50 to be the practical limit of least-squares "
        "identification; the table shows the time and memory to the largest n run here.",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(main(quick="--quick" in sys.argv))
