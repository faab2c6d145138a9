"""The reference study and batched identification on a GPU, when one is present.

Absolute throughput on the accelerator JAX finds (`jax.devices()[0]`), no baseline: the
reference Monte Carlo study (8-DOF chain, 2001 samples, 1% noise, configuration space) by
the exact Wishart path and by explicit noise, with default settings, compile time and run
time apart; and `jit(vmap(identify))` over B noise-free records. Without a GPU it says so
and measures nothing. On a GPU `_linalg` uses the backend's batched solvers (the
one-matrix-at-a-time loop is for CPU only).
"""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SRC = str(HERE.parent / "src")

CHILD = """
import json, sys, time
import jax, jax.numpy as jnp, numpy as np
import jaxvib as jv
dev = jax.devices()[0]
model = jv.systems.spring_mass_chain()
EXC = jv.BangBang(jnp.ones(8), np.linspace(0.2, 0.9, 8) * 1.18, np.linspace(0.0, 5.0, 8))
TS = jnp.linspace(0.0, 200.0, 2001)
study = jv.Study(model=model, excitation=EXC, ts=TS, noise=jv.GaussianNoise(relative=0.01),
                 identifier=jv.ConfigurationSpace(), simulator=jv.ZeroOrderHold())
quick = sys.argv[1] == "quick"
out = {"device": str(dev.device_kind), "platform": dev.platform, "devices": len(jax.devices())}
for method, trials in (("wishart", 20_000 if quick else 200_000), ("explicit", 2_000 if quick else 20_000)):
    t = time.perf_counter()
    r = jv.monte_carlo(study, trials=trials, key=jax.random.key(0), sampler=method, progress=False)
    total = time.perf_counter() - t
    out[method] = {"trials": trials, "seconds": total, **{k: r.stats[k] for k in (
        "compile_seconds", "run_seconds", "trials_per_second", "block")},
        "K_err_median": float(r.summary["matrix_relative_error"]["K"]["quantiles"][2])}
B = 256 if quick else 4096
L = 12
key = jax.random.key(1)
amps = jax.random.normal(key, (B, 8, L))
phases = jax.random.uniform(jax.random.fold_in(key, 1), (B, 8, L)) * 2 * jnp.pi
omegas = jnp.linspace(0.05, 1.5, L)
sim = jax.jit(jax.vmap(lambda A, P: jv.simulate(model, jv.Multisine(A, omegas, P), TS,
                                               simulator=jv.ZeroOrderHold())))
recs = sim(amps, phases)
ident = jax.jit(jax.vmap(lambda r: jv.identify(r, jv.ConfigurationSpace(), throw=False).model.K))
t = time.perf_counter(); K = ident(recs).block_until_ready(); comp = time.perf_counter() - t
best = float("inf")
for _ in range(3):
    t = time.perf_counter(); ident(recs).block_until_ready(); best = min(best, time.perf_counter() - t)
err = float(jnp.max(jnp.linalg.norm(K - model.K, axis=(1, 2)) / jnp.linalg.norm(model.K)))
out["identify"] = {"records": B, "seconds": best, "first_call_seconds": comp, "max_K_error": err}
print(json.dumps(out))
"""


def main(quick: bool = False) -> str:
    env = dict(os.environ, PYTHONPATH=SRC)
    probe = subprocess.run(
        [sys.executable, "-c", "import jax; print(jax.default_backend())"],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    backend = probe.stdout.strip().splitlines()[-1] if probe.returncode == 0 else "unknown"
    head = "## GPU throughput (bench_gpu.py)\n\n"
    if backend != "gpu":
        return head + f"No GPU present (JAX backend: {backend}); nothing measured."
    t0 = time.perf_counter()
    res = subprocess.run(
        [sys.executable, "-c", CHILD, "quick" if quick else "full"],
        env=env,
        capture_output=True,
        text=True,
        timeout=3000,
    )
    if res.returncode:
        raise RuntimeError(res.stderr[-3000:])
    r = json.loads(res.stdout.strip().splitlines()[-1])
    lines = [
        head.rstrip(),
        "",
        f"Device: {r['device']} ({r['devices']} device(s)); one run, {time.perf_counter() - t0:.0f} s.",
        "",
        "| reference study path | trials | compile (s) | run (s) | trials/s (run) | block | median rel. error of K |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for m in ("wishart", "explicit"):
        s = r[m]
        lines.append(
            f"| {m} | {s['trials']:,} | {s['compile_seconds']:.1f} | {s['run_seconds']:.2f} | "
            f"{s['trials_per_second']:,.0f} | {s['block']} | {s['K_err_median']:.4f} |"
        )
    i = r["identify"]
    lines += [
        "",
        f"Batched identification, `jit(vmap(identify))`: {i['records']:,} records of 2001 "
        f"samples in {i['seconds']:.3f} s ({i['records'] / i['seconds']:,.0f} records/s; "
        f"first call with compilation {i['first_call_seconds']:.1f} s); max rel. error of K "
        f"{i['max_K_error']:.1e}.",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(main(quick="--quick" in sys.argv))
