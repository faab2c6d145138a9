"""Peak memory of every least-squares path on a long record (issue 18: memory-lean
symmetric and Chebyshev paths).

A 2,000,000-sample record of an 8-DOF spring-mass chain (exact rows: random x, v, f with
the accelerations from the equation of motion, as in bench_scaling) is identified by
each path in a fresh subprocess; the table gives the peak resident memory of that
process (`ru_maxrss`, which includes the ~0.6 GB record itself and the JAX runtime), the
wall time (compile + run) and the relative error of K or M^-1 K.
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
path, m = sys.argv[1], int(sys.argv[2])
n = 8
model = jv.systems.spring_mass_chain(n)
rng = np.random.default_rng(0)
x, v, f = rng.standard_normal((m, n)), rng.standard_normal((m, n)), rng.standard_normal((m, n))
M, C, K = (np.asarray(getattr(model, k)) for k in "MCK")
a = np.linalg.solve(M, (f - v @ C.T - x @ K.T).T).T
rec = jv.TimeRecord(t=np.arange(m) * 1e-3, x=x, v=v, a=a, f=f)
del x, v, a, f
if path.startswith("chebyshev"):
    # Chebyshev needs smooth signals: x(t) a sum of sines over 20 s (m samples), v and a
    # exact derivatives, f from the equation of motion (B = I); a and f are measured.
    t = np.linspace(0.0, 20.0, m)
    w_, ph = np.linspace(0.2, 2.6, 16), rng.uniform(0, 2 * np.pi, (16, n))
    amp = rng.standard_normal((16, n))
    x, v, a = np.zeros((m, n)), np.zeros((m, n)), np.zeros((m, n))
    for k in range(16):
        arg = w_[k] * t[:, None] + ph[k][None, :]
        x += amp[k] * np.sin(arg)
        v += w_[k] * amp[k] * np.cos(arg)
        a -= w_[k] ** 2 * amp[k] * np.sin(arg)
    del arg
    f = a @ M.T + v @ C.T + x @ K.T
    rec = jv.TimeRecord(t=t, a=a, f=f)
    del x, v, a, f
ident = {
    "configuration-space": jv.ConfigurationSpace(),
    "configuration-space --symmetric": jv.ConfigurationSpace(symmetric=True),
    "known_mass": jv.ConfigurationSpace(known_mass=M),
    "known_mass, symmetric": jv.ConfigurationSpace(symmetric=True, known_mass=M),
    "state-space": jv.StateSpace(),
    "chebyshev (max_degree 100)": jv.Chebyshev(max_degree=100),
}[path]
t0 = time.perf_counter()
try:
    sol = jv.identify(rec, ident, throw=False)
    jax.block_until_ready(sol)
    if "state" in path or "chebyshev" in path:
        ref = np.linalg.solve(M, K); est = np.asarray(sol.model.MinvK)
    else:
        ref = K; est = np.asarray(sol.model.K)
    err = float(np.linalg.norm(est - ref) / np.linalg.norm(ref))
    res = "successful" if int(sol.result._value) == 0 else "code %d" % int(sol.result._value)
except Exception as e:  # reported, not hidden
    err, res = float("nan"), type(e).__name__ + ": " + str(e)[:80]
t = time.perf_counter() - t0
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
print(json.dumps({"path": path, "m": m, "seconds": t, "peak_gb": peak, "err": err, "result": res}))
"""

PATHS = (
    "configuration-space",
    "configuration-space --symmetric",
    "known_mass",
    "known_mass, symmetric",
    "state-space",
    "chebyshev (max_degree 100)",
)


def _one(path, m):
    env = dict(os.environ, PYTHONPATH=SRC, OMP_NUM_THREADS="1")
    out = subprocess.run(
        [sys.executable, "-c", CODE, path, str(m)], env=env, capture_output=True, text=True
    )
    if out.returncode != 0:
        return {
            "path": path,
            "m": m,
            "seconds": float("nan"),
            "peak_gb": float("nan"),
            "err": float("nan"),
            "result": "crashed: " + out.stderr.strip()[-120:],
        }
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(quick: bool = False, paths=PATHS) -> str:
    m = 200_000 if quick else 2_000_000
    rows = [_one(p, m) for p in paths]  # one process at a time (the machine is shared)
    lines = [
        f"### Peak memory on a {m:,} x 8 record (each path in its own process)",
        "",
        "| path | result | peak RSS (GB) | time (s) | rel. error of K (M^-1 K) |",
        "| --- | --- | ---: | ---: | ---: |",
    ]
    for r in rows:
        lines.append(
            f"| {r['path']} | {r['result']} | {r['peak_gb']:.2f} | {r['seconds']:.1f} | "
            f"{r['err']:.2e} |"
        )
    lines.append("")
    lines.append(
        "Chebyshev is identified from a and f of a smooth record (sums of sines, 20 s); "
        "above 0.5 GB of basis it streams the series fit and the regression over "
        "4096-sample blocks (a QR triangle updated in `lax.scan`), so neither the m x N "
        "basis nor the regressor is held. Its default degree grows as sqrt(9 m) (4,243 "
        "terms at 2e6 samples, m N^2 = 3.6e13 multiply-adds): that is refused with a "
        "message asking for `max_degree` near omega_max (t1 - t0) / 2 + 30."
    )
    return "\n".join(lines)


if __name__ == "__main__":
    # `python bench_memory.py [--quick] [PATH ...]`: every path, or the named ones.
    names = [a for a in sys.argv[1:] if a != "--quick"]
    print(main(quick="--quick" in sys.argv, paths=tuple(names) or PATHS))
