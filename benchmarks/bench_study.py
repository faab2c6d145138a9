"""The reference Monte Carlo study: default settings with compilation, and jaxvib's three
sampling paths, versus the numpy loop.

Configuration-space identification of the 8-DOF spring-mass chain (Fig. 1) under eight
independent bang-bang forces, 2001 samples (dt = 0.1 s), 1% noise on x, v, a. Every
trial draws the noise, identifies M, C, K, computes the 16 eigenvalues and the relative
matrix errors. Each timing runs in a fresh subprocess: numpy with one BLAS thread (one
process, and two processes with multiprocessing), jaxvib on one device and on every core
(its default).
"""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

HERE = Path(__file__).resolve().parent
SRC = str(HERE.parent / "src")

SETUP = """
import numpy as np, jax.numpy as jnp, jaxvib as jv
model = jv.systems.spring_mass_chain()
EXC = jv.BangBang(jnp.ones(8), np.linspace(0.2, 0.9, 8) * 1.18, np.linspace(0.0, 5.0, 8))
TS = jnp.linspace(0.0, 200.0, 2001)
study = jv.Study(model=model, excitation=EXC, ts=TS, noise=jv.GaussianNoise(relative=0.01),
                 identifier=jv.ConfigurationSpace(), simulator=jv.ZeroOrderHold())
"""

NUMPY = """
import time, json, sys, multiprocessing as mp
import numpy as np

def loop(args):
    a, v, x, U, sx, sv, sa, M0, C0, K0, seed, trials = args
    rng = np.random.default_rng(seed)
    m, n = x.shape
    out = np.empty((trials, 3))
    for i in range(trials):
        an = a + sa * rng.standard_normal((m, n))
        vn = v + sv * rng.standard_normal((m, n))
        xn = x + sx * rng.standard_normal((m, n))
        P = np.linalg.lstsq(np.hstack([an, vn, xn]), U, rcond=None)[0]
        M, C, K = P[:n].T, P[n:2 * n].T, P[2 * n:].T
        MK = np.linalg.solve(M, np.hstack([K, C]))
        A = np.block([[np.zeros((n, n)), np.eye(n)], [-MK[:, :n], -MK[:, n:]]])
        np.linalg.eigvals(A)
        out[i] = [np.linalg.norm(M - M0) / np.linalg.norm(M0),
                  np.linalg.norm(C - C0) / np.linalg.norm(C0),
                  np.linalg.norm(K - K0) / np.linalg.norm(K0)]
    return out

if __name__ == "__main__":
    d = np.load(sys.argv[1])
    trials, procs = int(sys.argv[2]), int(sys.argv[3])
    rms = lambda q: 0.01 * np.sqrt(np.mean(q**2, axis=0))
    base = (d["a"], d["v"], d["x"], d["U"], rms(d["x"]), rms(d["v"]), rms(d["a"]), d["M"], d["C"], d["K"])
    loop(base + (99, 5))  # warm-up
    t = time.perf_counter()
    if procs == 1:
        res = loop(base + (0, trials))
    else:
        with mp.get_context("fork").Pool(procs) as pool:
            res = np.concatenate(pool.map(loop, [base + (s, trials // procs) for s in range(procs)]))
    dt = time.perf_counter() - t
    # Peak dgemm rate on this machine with the same BLAS (procs threads) for the floor.
    A = np.random.default_rng(0).standard_normal((1000, 1000))
    A @ A
    t = time.perf_counter(); [A @ A for _ in range(5)]; g = 5 * 2e9 / (time.perf_counter() - t)
    rng = np.random.default_rng(0)
    t = time.perf_counter(); rng.standard_normal(10_000_000); ns = (time.perf_counter() - t) / 1e7 * 1e9
    A16 = rng.standard_normal((16, 16))
    t = time.perf_counter(); [np.linalg.eigvals(A16) for _ in range(2000)]; eig = (time.perf_counter() - t) / 2000
    print(json.dumps({"seconds": dt, "trials": len(res), "K_err_median": float(np.median(res[:, 2])),
                      "gflops": g / 1e9, "ns_per_normal": ns, "eig_seconds": eig}))
"""

JAX = """
import time, json, sys
t_start = time.perf_counter()
import jax
{setup}
trials, method, impl = int(sys.argv[1]), sys.argv[2], sys.argv[3]
key = jax.random.key(0, impl=impl)
kw = dict(sampler=method, progress=False)
if sys.argv[4] == "cold":  # the user's first call: compilation included
    t = time.perf_counter()
    r = jv.monte_carlo(study, trials=trials, key=key, **kw)
    dt = time.perf_counter() - t
else:
    jv.monte_carlo(study, trials=1, key=key, **kw)  # warm-up: compiles the same program
    t = time.perf_counter()
    r = jv.monte_carlo(study, trials=trials, key=key, **kw)
    dt = time.perf_counter() - t
s = r.summary["matrix_relative_error"]
out = {{"seconds": dt, "process_seconds": time.perf_counter() - t_start, "trials": r.trials,
  "devices": len(jax.devices()), "compile_seconds": r.stats["compile_seconds"],
  "run_seconds": r.stats["run_seconds"], "block": r.stats["block"],
  "K_err_median": float(s["K"]["quantiles"][2]), "K_err_median_se": float(s["K"]["quantiles_se"][2]),
  "M_err_mean": float(s["M"]["mean"]), "M_err_mean_se": float(s["M"]["mean_se"]),
  "ok": r.summary["successful"]}}
if sys.argv[5] == "eig":  # the floor: 16 x 16 eigenvalues as the batched trial computes them
    import jax.numpy as jnp
    from jaxvib import _linalg
    A = jax.random.normal(jax.random.key(1), (4096, 16, 16))
    f = jax.jit(jax.vmap(_linalg.eigvals))
    f(A).block_until_ready()
    best = min((lambda t0: (f(A).block_until_ready(), time.perf_counter() - t0)[1])(time.perf_counter()) for _ in range(5))
    out["eig_seconds"] = best / 4096
print(json.dumps(out))
"""


def _env(devices: int | None = None, blas_threads: int = 1, cache: str | None = None) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAXVIB_")}
    env.update(
        PYTHONPATH=SRC,
        OPENBLAS_NUM_THREADS=str(blas_threads),
        OMP_NUM_THREADS=str(blas_threads),
        MKL_NUM_THREADS=str(blas_threads),
    )
    for var in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE", "XLA_FLAGS"):
        env.pop(var, None)
    # default: every core (jaxvib's own default since session 13; set explicitly so that an
    # inherited JAXVIB_HOST_DEVICES does not change the rows)
    env["JAXVIB_HOST_DEVICES"] = str(devices) if devices else "auto"
    if cache:
        env["JAXVIB_CACHE_DIR"] = cache
    return env


def _run(code: str, args, env) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", code, *map(str, args)],
        env=env,
        capture_output=True,
        text=True,
        timeout=3000,
    )
    if out.returncode:
        raise RuntimeError(out.stderr[-3000:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def _record(path: Path) -> None:
    code = SETUP + textwrap.dedent(f"""
        import numpy as np
        r = jv.simulate(model, EXC, TS, simulator=jv.ZeroOrderHold())
        np.savez({str(path)!r}, a=r.a, v=r.v, x=r.x, U=r.forces, M=model.M, C=model.C, K=model.K)
    """)
    subprocess.run([sys.executable, "-c", code], env=_env(), check=True, timeout=600)


def main(quick: bool = False) -> str:
    import tempfile

    trials = 10_000
    np_trials = 1000 if quick else 4000
    ex_trials = 1000 if quick else 4000
    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "record.npz"
        _record(rec)
        np1 = _run(NUMPY, [rec, np_trials, 1], _env())
        np2 = _run(NUMPY, [rec, np_trials, 2], _env())
        jx = JAX.format(setup=SETUP)
        cache = str(Path(tmp) / "cache")
        # The reference study as a user runs it: default settings (method "auto" = the
        # exact Wishart path, every core, default chunks), compilation included, in a fresh
        # process with an empty cache, then again with the cache the first run filled.
        cold = _run(jx, [trials, "auto", "threefry2x32", "cold", "no"], _env(cache=cache))
        warm = _run(jx, [trials, "auto", "threefry2x32", "cold", "no"], _env(cache=cache))
        runs = {
            "explicit (QR of the full noisy record)": _run(
                jx, [ex_trials, "explicit", "threefry2x32", "warm", "no"], _env(1)
            ),
            "gram (explicit noise, q x q Gram root)": _run(
                jx, [ex_trials, "gram", "threefry2x32", "warm", "no"], _env(1)
            ),
            "wishart (exact fast path, default)": _run(
                jx, [trials, "wishart", "threefry2x32", "warm", "eig"], _env(1)
            ),
            "explicit, all cores (default)": _run(
                jx, [ex_trials, "explicit", "threefry2x32", "warm", "no"], _env()
            ),
            "gram, all cores (default)": _run(
                jx, [ex_trials, "gram", "threefry2x32", "warm", "no"], _env()
            ),
            "wishart, all cores (default)": _run(
                jx, [trials, "wishart", "threefry2x32", "warm", "no"], _env()
            ),
        }
    per_np1 = np1["seconds"] / np1["trials"]
    per_np2 = np2["seconds"] / np2["trials"]
    m, n, q = 2001, 8, 32
    # Floors per core on this machine: the explicit-noise study must draw m * 3n normals and
    # form the q x q Gram matrix of the noisy data (2 m q^2 flops); the exact Wishart study
    # must draw q k + k(k-1)/2 normals (k noisy columns) and solve a q x q problem (~4 q^3
    # flops); both report 16 eigenvalues (the faster of numpy's dgeev per call and the
    # batched LAPACK call inside the jaxvib trial).
    gf1 = np1["gflops"]  # one BLAS thread
    ns = np1["ns_per_normal"]
    k = 3 * n  # noisy columns
    w = runs["wishart (exact fast path, default)"]
    eig = min(np1["eig_seconds"], w["eig_seconds"])
    core_explicit = m * k * ns * 1e-9 + 2 * m * q * q / (gf1 * 1e9) + eig
    core_wishart = (q * k + k * (k - 1) / 2) * ns * 1e-9 + 4 * q**3 / (gf1 * 1e9) + eig
    cores = os.cpu_count() or 1
    lines = [
        "## Monte Carlo study (bench_study.py)",
        "",
        "Reference study: configuration-space identification of the 8-DOF spring-mass chain, "
        "eight independent bang-bang forces, 2001 samples (dt = 0.1 s), 1% noise on x, v, a; "
        "per trial: noise, M, C, K, 16 eigenvalues, relative errors. numpy: "
        "`numpy.linalg.lstsq` per trial, one BLAS thread, one process and two processes "
        f"({np_trials} trials). Each timing in a fresh process; the machine is shared, so "
        "absolute rates vary between runs.",
        "",
        f"**Default settings, compilation included** ({trials:,} trials, `monte_carlo(study, "
        "trials=..., key=...)` with nothing else: the exact Wishart path, every core, "
        "default chunks; time of the call in a fresh process):",
        "",
        "| run | seconds | of which compile | run | x numpy (1 proc) | x numpy (2 procs) |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, r in (("empty cache (first run)", cold), ("warm cache (second process)", warm)):
        lines.append(
            f"| {name}, {r['devices']} devices | {r['seconds']:.2f} | {r['compile_seconds']:.2f} | "
            f"{r['run_seconds']:.2f} | {per_np1 * trials / r['seconds']:.1f} | "
            f"{per_np2 * trials / r['seconds']:.1f} |"
        )
    lines += [
        "",
        "**Each path after compilation** (warm-up: `monte_carlo(..., trials=1)`, which "
        "compiles the same program):",
        "",
        "| path | devices | trials | seconds | trials/s | x numpy (1 proc) | x numpy (2 procs) | median rel. error of K |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
        f"| numpy loop, 1 process | 1 | {np1['trials']} | {np1['seconds']:.2f} | {1 / per_np1:,.0f} | 1.0 | {per_np2 / per_np1:.2f} | {np1['K_err_median']:.4f} |",
        f"| numpy loop, 2 processes | 2 | {np2['trials']} | {np2['seconds']:.2f} | {1 / per_np2:,.0f} | {per_np1 / per_np2:.2f} | 1.0 | {np2['K_err_median']:.4f} |",
    ]
    for name, r in runs.items():
        per = r["seconds"] / r["trials"]
        lines.append(
            f"| jaxvib {name} | {r['devices']} | {r['trials']} | {r['seconds']:.2f} | {1 / per:,.0f} | "
            f"{per_np1 / per:.1f} | {per_np2 / per:.1f} | {r['K_err_median']:.4f} +- {r['K_err_median_se']:.4f} |"
        )
    e = runs["explicit (QR of the full noisy record)"]
    lines += [
        "",
        f"Distribution check: mean relative error of M is {e['M_err_mean']:.5f} +- "
        f"{e['M_err_mean_se']:.5f} (explicit) and {w['M_err_mean']:.5f} +- {w['M_err_mean_se']:.5f} "
        "(Wishart), independent keys.",
        "",
        f"Floor per core on this machine (measured: {gf1:.1f} GFLOP/s dgemm on one thread, "
        f"{ns:.1f} ns per normal with numpy's ziggurat, {eig * 1e6:.0f} us for the 16 "
        f"eigenvalues: numpy {np1['eig_seconds'] * 1e6:.0f} us per call, jaxvib's batched "
        f"LAPACK call {w['eig_seconds'] * 1e6:.0f} us per matrix): explicit noise needs "
        f"{m * k:,} normals, a {m} x {q} Gram matrix and the eigenvalues per trial, at least "
        f"{core_explicit * 1e6:.0f} us per trial and core; the exact Wishart draw needs "
        f"{q * k + k * (k - 1) // 2:,} normals, O(q^3) flops and the eigenvalues, at least "
        f"{core_wishart * 1e6:.1f} us per trial and core ({cores / core_wishart:,.0f} "
        f"trials/s on all {cores} cores). Share of the floor for the cores each run used:",
        "",
        "| path | devices | floor (trials/s) | share of its floor |",
        "| --- | ---: | ---: | ---: |",
    ]
    for name, r in runs.items():
        per = r["seconds"] / r["trials"]
        fl = (core_wishart if name.startswith("wishart") else core_explicit) / r["devices"]
        lines.append(f"| {name} | {r['devices']} | {1 / fl:,.0f} | {fl / per:.1%} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(main(quick="--quick" in sys.argv))
