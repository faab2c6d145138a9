"""Model updating of an FE beam from its lowest modes: jaxvib `update_model` vs the common
practice, `scipy.optimize.least_squares` with finite-difference sensitivities.

Same problem for both: the `fe_beam` cantilever (Fig. 3 parameters) with EI in 5 or 10
zones; "measured" = exact modes of the beam with two damaged zones (EI3 -20 %, EI last-2
-10 %) at every 10th/20th transverse DOF; all EI zones free in log coordinates; residuals
(frequency and projected mode-shape misfits, each divided by 1 % standard errors) and the
MAC pairing at the nominal model are identical.

- jaxvib: Gauss-Newton on optimistix with exact JAX sensitivities (shift-invert subspace
  iteration for the lowest modes on block-tridiagonal matrices, `BandedModes`, the
  default above 50 DOFs for banded models), one jit. The 1000-DOF case also runs with
  the dense `SubspaceModes()` (the default before `BandedModes`) in the same run.
- scipy: `least_squares(method="trf", jac="2-point")`, each residual through
  `scipy.sparse.linalg.eigsh(K, k, M, sigma=0)` on sparse matrices (shift-invert ARPACK,
  the lowest modes only; the best scipy tool for large FE models).

Each runs in its own subprocess (so its peak resident memory, `ru_maxrss`, is its own),
BLAS on one thread for scipy; jaxvib times are the first call (with compilation) and a
second call (compiled). The machine is a shared 2-core box: absolute times carry its load.
"""

import json
import os
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

CASES_QUICK = [(50, 5, 10, 10)]  # (elements, zones, modes, sensor stride in DOFs)
CASES_FULL = [(50, 5, 10, 10), (500, 10, 15, 20)]


def _problem(n_el, zones, n_modes, stride, path):
    import jax.numpy as jnp

    import jaxvib as jv

    b = jv.fe_beam(n_el, zones=zones).with_free([f"EI{i}" for i in range(1, zones + 1)])
    dam = b.scaled({"EI3": 0.8, f"EI{zones - 1}": 0.9})
    sensors = list(range(0, b.n, stride))
    M, _, K = dam.matrices(dam.theta)
    eig = jv.SubspaceModes()
    lam, Phi = eig(K, M, n_modes)
    data = jv.MeasuredModes(jnp.sqrt(lam), Phi[np.asarray(sensors)], sensors)
    np.savez(
        path,
        omega=np.asarray(data.omega),
        shapes=np.asarray(data.shapes),
        sensors=np.asarray(sensors),
        omega_std=np.asarray(data.omega_std),
        shape_std=np.asarray(data.shape_std),
        truth=np.asarray(dam.theta[:zones]),
        theta=np.asarray(b.theta),
        n=b.n,
        zones=zones,
        **{
            f"{w}_{k}": np.asarray(getattr(b, w)[k])
            for w in ("param", "row", "col", "value")
            for k in "MK"
        },
    )
    return b, data


def _child_jax(n_el, zones, n_modes, stride, path, solver="default"):
    import jaxvib as jv

    b, data = _problem(n_el, zones, n_modes, stride, path)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    nc = n_modes + 5
    es = jv.SubspaceModes() if solver == "dense" else None
    t0 = time.perf_counter()
    sol = jv.update_model(b, data, n_candidates=nc, eigensolver=es)
    sol.theta.block_until_ready()
    first = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), time.process_time()
    sol = jv.update_model(b, data, n_candidates=nc, eigensolver=es)
    sol.theta.block_until_ready()
    second, cpu = time.perf_counter() - t0, time.process_time() - c0
    truth = np.load(path)["truth"]
    err = float(np.max(np.abs(np.asarray(sol.theta[:zones]) / truth - 1)))
    print(
        json.dumps(
            {
                "first": first,
                "time": second,
                "cpu": cpu,
                "iterations": int(sol.stats["iterations"]),
                "error": err,
                "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                "before_mb": before,
            }
        )
    )


def _child_scipy(path):
    import scipy.sparse as sp
    from scipy.optimize import least_squares
    from scipy.sparse.linalg import eigsh

    d = np.load(path)
    n, zones = int(d["n"]), int(d["zones"])
    theta0 = d["theta"]
    sens = d["sensors"]
    k = d["omega"].shape[0]
    nc = k + 5

    def mats(theta):
        # Sparse assembly (duplicates summed), as an FE code would hand them to ARPACK.
        return [
            sp.csc_matrix(
                (theta[d[f"param_{w}"]] * d[f"value_{w}"], (d[f"row_{w}"], d[f"col_{w}"])),
                shape=(n, n),
            )
            for w in "MK"
        ]

    def modes(z):
        theta = theta0.copy()
        theta[:zones] = theta0[:zones] * np.exp(z)
        M, K = mats(theta)
        # Shift-invert Lanczos about 0 (sparse LU of K): the lowest nc modes only, resolved
        # to rounding. (Dense eigh(K, M) goes through M^-1/2 K M^-1/2 and misses omega_1 of
        # the 1000-DOF beam by ~1e-3 relative, more than the damage is resolved to.)
        lam, Phi = eigsh(K, nc, M, sigma=0.0, which="LM", v0=np.ones(n))
        order = np.argsort(lam)
        return lam[order], Phi[:, order]

    lam0, Phi0 = modes(np.zeros(zones))
    e = d["shapes"]
    P = Phi0[sens]
    macs = (e.T @ P) ** 2 / (np.sum(e * e, 0)[:, None] * np.sum(P * P, 0)[None, :])
    pairs = np.argmax(macs, axis=1)

    def resid(z):
        lam, Phi = modes(z)
        lam, P = lam[pairs], Phi[sens][:, pairs]
        r_w = (np.sqrt(np.clip(lam, 0, None)) - d["omega"]) / d["omega_std"]
        alpha = np.sum(e * P, 0) / np.sum(P * P, 0)
        return np.concatenate([r_w, ((e - alpha * P) / d["shape_std"]).ravel()])

    # One BLAS thread: OPENBLAS/OMP/MKL_NUM_THREADS=1 in this process's environment.
    t0, c0 = time.perf_counter(), time.process_time()
    res = least_squares(resid, np.zeros(zones), jac="2-point", xtol=1e-12, ftol=1e-12, gtol=1e-12)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    err = float(np.max(np.abs(theta0[:zones] * np.exp(res.x) / d["truth"] - 1)))
    print(
        json.dumps(
            {
                "time": dt,
                "cpu": cpu,
                "iterations": int(res.njev),
                "nfev": int(res.nfev),
                "error": err,
                "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            }
        )
    )


def _run(args, env_extra):
    env = dict(os.environ, **env_extra)
    for key in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE"):
        env.pop(key, None)
    out = subprocess.run(
        [sys.executable, *args], env=env, capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


ONE_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def main(quick: bool = False, only_dofs: int | None = None) -> str:
    rows = []
    cases = CASES_QUICK if quick else CASES_FULL
    if only_dofs is not None:
        cases = [c for c in CASES_FULL if 2 * c[0] == only_dofs]
    with tempfile.TemporaryDirectory() as tmp:
        for case in cases:
            path = os.path.join(tmp, f"beam{case[0]}.npz")
            me = os.path.abspath(__file__)
            jx = _run([me, "--child-jax", *map(str, case), path], ONE_THREAD)
            sp = _run([me, "--child-scipy", path], ONE_THREAD)
            rows.append((case, "BandedModes (default)", jx, sp))
            if 2 * case[0] >= 1000:
                dn = _run([me, "--child-jax", *map(str, case), path, "dense"], ONE_THREAD)
                rows.append((case, "SubspaceModes (dense)", dn, sp))
    out = [
        "## Model updating from modes (FE beam)",
        "",
        "EI per zone updated from the lowest modes at a sensor subset (exact data of a beam "
        "with two damaged zones). jaxvib `update_model` (Gauss-Newton, exact JAX "
        "sensitivities; shift-invert subspace iteration for the lowest modes on "
        "block-tridiagonal matrices, `BandedModes`; at 1000 DOFs also the dense "
        "`SubspaceModes` in the same run) "
        "vs scipy `least_squares` (TRF, 2-point finite differences, sparse shift-invert "
        "`eigsh(K, k, M, sigma=0)` per residual). One BLAS thread in both processes (XLA's own "
        "matmuls use its 2-thread pool). Each in its own process; peak = max resident set "
        "size of that process. jaxvib 'first' includes compilation; 'CPU s' = process CPU "
        "time of the timed (compiled) call, all threads. Shared 2-core machine: wall times "
        "carry its load (several engineers running tests at once); CPU time less so.",
        "",
        "| DOFs | zones | modes | sensors | jaxvib eigensolver | jaxvib iters | "
        "jaxvib s (first) | jaxvib s | jaxvib CPU s | jaxvib max rel err | jaxvib peak MB "
        "(before update) | scipy Jacobians (fev) | scipy s | "
        "scipy CPU s | scipy max rel err | scipy peak MB |",
        "| ---: | ---: | ---: | ---: | :--- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | "
        "---: | ---: | ---: | ---: |",
    ]
    for (n_el, zones, k, stride), label, jx, sp in rows:
        n = 2 * n_el
        out.append(
            f"| {n} | {zones} | {k} | {len(range(0, n, stride))} | {label} | "
            f"{jx['iterations']} | "
            f"{jx['first']:.2f} | {jx['time']:.2f} | {jx['cpu']:.2f} | {jx['error']:.1e} | "
            f"{jx['peak_mb']:.0f} ({jx['before_mb']:.0f}) | {sp['iterations']} ({sp['nfev']}) | "
            f"{sp['time']:.2f} | "
            f"{sp['cpu']:.2f} | {sp['error']:.1e} | "
            f"{sp['peak_mb']:.0f} |"
        )
    return "\n".join(out)


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child-jax"]:
        _child_jax(*map(int, sys.argv[2:6]), *sys.argv[6:8])
    elif sys.argv[1:2] == ["--child-scipy"]:
        _child_scipy(sys.argv[2])
    else:
        only = [int(a.split("=")[1]) for a in sys.argv[1:] if a.startswith("--dofs=")]
        print(main(quick="--quick" in sys.argv, only_dofs=only[0] if only else None))
