"""Batched transient identification: jaxvib (jit + vmap over B records) against a numpy
loop (`numpy.linalg.lstsq` per record, one BLAS thread) on the same records.

Records: the 8-DOF spring-mass chain, 2001 samples each, every record with its own
8-channel multisine forcing (exact zero-order-hold simulation, noise-free). Both sides
solve the configuration-space least squares of Eq. (3), Z = [a v x] (2001 x 24), U = f.
"""

import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxvib as jv

M_SAMPLES = 2001

_NUMPY_LOOP = textwrap.dedent(
    """
    import json, sys, time
    import numpy as np
    z = np.load(sys.argv[1])
    x, v, a, f = z["x"], z["v"], z["a"], z["f"]
    def fit(i):
        Z = np.hstack([a[i], v[i], x[i]])
        P = np.linalg.lstsq(Z, f[i], rcond=None)[0]
        return P
    fit(0)
    t0 = time.perf_counter()
    Ps = [fit(i) for i in range(x.shape[0])]
    batch = time.perf_counter() - t0
    lat = []
    for _ in range(20):
        t1 = time.perf_counter(); fit(0); lat.append(time.perf_counter() - t1)
    np.save(sys.argv[2], np.stack([P[16:].T for P in Ps]))
    print(json.dumps({"batch": batch, "latency": float(np.min(lat))}))
    """
)


def _records(B: int, seed: int = 0):
    model = jv.systems.spring_mass_chain()
    ts = jnp.linspace(0.0, 200.0, M_SAMPLES)
    L = 12
    key = jax.random.key(seed)
    amps = jax.random.normal(key, (B, 8, L))
    phases = jax.random.uniform(jax.random.fold_in(key, 1), (B, 8, L)) * 2 * jnp.pi
    omegas = jnp.linspace(0.05, 1.5, L)
    sim = jax.jit(
        jax.vmap(
            lambda A, P: jv.simulate(
                model, jv.Multisine(A, omegas, P), ts, simulator=jv.ZeroOrderHold()
            )
        )
    )
    return model, sim(amps, phases)


def _time(fn, *args, repeat=3):
    jax.block_until_ready(fn(*args))  # warm-up (compile)
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def _rel(K, K0):
    return float(np.max(np.linalg.norm(K - K0[None], axis=(1, 2)) / np.linalg.norm(K0)))


def _jax_child(B: int, path: str) -> None:
    """Simulate B records, save them for the numpy loop, time jaxvib on them."""
    model, recs = _records(B)
    np.savez(
        path,
        **{q: np.asarray(getattr(recs, q)) for q in ("x", "v", "a", "f")},
        K=np.asarray(model.K),
    )
    batched = jax.jit(
        jax.vmap(lambda r: jv.identify(r, jv.ConfigurationSpace(), throw=False).model.K)
    )
    single = jax.jit(lambda r: jv.identify(r, jv.ConfigurationSpace(), throw=False).model.K)

    def diagnosed(r):  # K with the result code, rank and condition number (kept, not DCE'd)
        sol = jv.identify(r, jv.ConfigurationSpace(), throw=False)
        return sol.model.K, sol.result, sol.stats["rank"], sol.stats["condition_number"]

    t_batch = _time(batched, recs)
    err = _rel(np.asarray(batched(recs)), np.asarray(model.K))
    one = jax.tree.map(lambda x: x[0], recs)
    t_one = _time(single, one, repeat=20)
    t_diag = _time(jax.jit(diagnosed), one, repeat=20)
    t_full = _time(
        jax.jit(lambda r: jv.identify(r, jv.ConfigurationSpace(), throw=False)), one, repeat=20
    )
    print(
        json.dumps(
            {
                "batch": t_batch,
                "latency": t_one,
                "latency_diagnosed": t_diag,
                "latency_full": t_full,
                "error": err,
            }
        )
    )


def _run(code_or_args, env_extra, *argv):
    env = dict(os.environ, **env_extra)
    for k in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE"):
        env.pop(k, None)
    res = subprocess.run(
        [sys.executable, *code_or_args, *argv],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(res.stdout.strip().splitlines()[-1])


ONE_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
# XLA on one thread too: on this shared 2-core machine XLA's thread pool otherwise
# stalls behind other processes, and one thread is the like-for-like comparison.
XLA_ONE_THREAD = {
    "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
    **ONE_THREAD,
}


def main(quick: bool = False) -> str:
    sizes = (10, 100) if quick else (100, 1000)
    rows, latency = [], None
    with tempfile.TemporaryDirectory() as d:
        for B in sizes:
            data, out = os.path.join(d, f"recs{B}.npz"), os.path.join(d, f"K{B}.npy")
            jx = _run([os.path.abspath(__file__), "--child-jax"], XLA_ONE_THREAD, str(B), data)
            npr = _run(["-c", _NUMPY_LOOP], ONE_THREAD, data, out)
            K0 = np.load(data)["K"]
            rows.append((B, jx["batch"], npr["batch"], jx["error"], _rel(np.load(out), K0)))
            if latency is None:
                latency = (
                    jx["latency"],
                    npr["latency"],
                    jx["latency_diagnosed"],
                    jx["latency_full"],
                )
    out = [
        "## Batched transient identification (configuration space)",
        "",
        f"Spring-mass chain (n = 8), {M_SAMPLES} samples per record, Z is {M_SAMPLES} x 24. "
        "jaxvib: `jit(vmap(identify))` (one Householder QR of the raw [Z U], the singular "
        "values of the column-scaled triangle for rank and condition number, a triangular "
        "solve; the SVD solve only when rank deficient). numpy: a Python loop of "
        "`numpy.linalg.lstsq` (LAPACK gelsd). Both in subprocesses on one thread (XLA "
        "intra-op and BLAS); best of 3 after warm-up, same records; single-record latency "
        "best of 20 calls each.",
        "",
        "| records B | jaxvib (s) | numpy loop (s) | numpy / jaxvib | max rel. error K: jaxvib "
        "| numpy |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for B, tj, tn, ej, en in rows:
        out.append(f"| {B} | {tj:.3f} | {tn:.3f} | {tn / tj:.2f} | {ej:.1e} | {en:.1e} |")
    tj, tn, td, tf = latency
    out += [
        "",
        f"Single-record latency (best of 20, after compilation): jaxvib (jitted, K only) "
        f"{tj * 1e3:.2f} ms, numpy lstsq {tn * 1e3:.2f} ms (numpy / jaxvib = {tn / tj:.2f}); "
        f"jaxvib returning K with the result code, rank and condition number "
        f"{td * 1e3:.2f} ms ({tn / td:.2f}); the whole `Identification` (noise-floor, "
        f"whiteness and identifiability checks, standard errors) {tf * 1e3:.2f} ms "
        f"({tn / tf:.2f}).",
    ]
    return "\n".join(out)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child-jax":
        _jax_child(int(sys.argv[2]), sys.argv[3])
    else:
        print(main(quick="--quick" in sys.argv))
