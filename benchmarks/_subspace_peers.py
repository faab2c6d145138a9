"""Peer subspace identifiers for bench_subspace.py, run inside the peer venv (never the
project env): mdof SRIM and OKID-ERA, nfoursid, SIPPY N4SID / MOESP, pyOMA2 SSI (IOcov).

    python _subspace_peers.py IN.npz OUT.npz

IN.npz: `u` (S, m, r) inputs, `y` (S, m, p) outputs, `dt`, `order`, and `configs`: a JSON
string, a list of {"tool": ..., "setting": {...}}. For every config and record this writes
the discrete realisation's continuous eigenvalues log(mu)/dt, (A, B, C, D) when asked
(`keep_abcd`), and the wall / CPU seconds of the identification call; a failing call
leaves NaN and its error message in `errors` (JSON).
"""

import json
import os
import sys
import time
import warnings

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np  # noqa: E402

warnings.filterwarnings("ignore")


def _mdof_srim(u, y, dt, order, horizon):
    from mdof import realize

    return realize.srim(u.T, y.T, horizon=horizon, order=order, threads=1)


def _mdof_okid_era(u, y, dt, order, markov, horizon):
    import mdof

    return mdof.sysid(
        u.T, y.T, method="okid-era", order=order, m=markov, horizon=horizon, nc=horizon
    )


def _nfoursid(u, y, dt, order, block_rows):
    import pandas as pd
    from nfoursid.nfoursid import NFourSID

    cols_u = [f"u{k}" for k in range(u.shape[1])]
    cols_y = [f"y{k}" for k in range(y.shape[1])]
    df = pd.DataFrame(np.concatenate([u, y], axis=1), columns=cols_u + cols_y)
    nf = NFourSID(df, output_columns=cols_y, input_columns=cols_u, num_block_rows=block_rows)
    nf.subspace_identification()
    ss, _ = nf.system_identification(rank=order)
    return ss.a, ss.b, ss.c, ss.d


def _sippy(method):
    def run(u, y, dt, order, f):
        from sippy_unipi import system_identification

        sys_id = system_identification(
            y.T,
            u.T,
            method,
            SS_fixed_order=order,
            SS_f=f,
            SS_p=f,
            SS_D_required=True,
            tsample=dt,
        )
        return sys_id.A, sys_id.B, sys_id.C, sys_id.D

    return run


def _pyoma2_ssi(u, y, dt, order, br):
    from pyoma2.functions import ssi

    H, _ = ssi.build_hank(Y=y.T, Yref=y.T, br=br, method="IOcov", U=u.T)
    _, A, C, _ = ssi.SSI_fast(H, br, order, step=order)
    A, C = A[-1], C[-1]
    nan_b = np.full((A.shape[0], u.shape[1]), np.nan)  # SSI-IOcov gives A, C only
    return A, nan_b, C, np.full((C.shape[0], u.shape[1]), np.nan)


TOOLS = {
    "mdof SRIM": _mdof_srim,
    "mdof OKID-ERA": _mdof_okid_era,
    "nfoursid": _nfoursid,
    "SIPPY N4SID": _sippy("N4SID"),
    "SIPPY MOESP": _sippy("MOESP"),
    "pyOMA2 SSI-IOcov": _pyoma2_ssi,
}


def main(src: str, dst: str) -> None:
    d = np.load(src)
    u, y, dt, order = d["u"], d["y"], float(d["dt"]), int(d["order"])
    configs = json.loads(str(d["configs"]))
    keep_abcd = bool(d["keep_abcd"]) if "keep_abcd" in d.files else False
    out, errors = {}, {}
    for c, cfg in enumerate(configs):
        fn = TOOLS[cfg["tool"]]
        S = u.shape[0]
        lam = np.full((S, order), np.nan + 0j)
        wall, cpu = np.full(S, np.nan), np.full(S, np.nan)
        abcd = []
        for s in range(S):
            try:
                t0, c0 = time.perf_counter(), time.process_time()
                A, B, C, D = fn(u[s], y[s], dt, order, **cfg["setting"])
                wall[s], cpu[s] = time.perf_counter() - t0, time.process_time() - c0
                mu = np.linalg.eigvals(np.asarray(A, dtype=float)).astype(complex)
                lam[s, : mu.shape[0]] = np.log(mu) / dt
                abcd.append([np.asarray(q, dtype=float) for q in (A, B, C, D)])
            except Exception as e:  # noqa: BLE001 - reported in the table
                errors[str(c)] = f"{type(e).__name__}: {str(e)[:200]}"
                abcd.append(None)
        out[f"lam_{c}"], out[f"wall_{c}"], out[f"cpu_{c}"] = lam, wall, cpu
        if keep_abcd:
            for s, mats in enumerate(abcd):
                if mats is not None:
                    for name, q in zip("ABCD", mats, strict=True):
                        out[f"{name}_{c}_{s}"] = q
    np.savez(dst, errors=json.dumps(errors), **out)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
