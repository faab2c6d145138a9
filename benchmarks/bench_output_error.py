"""OutputError (maximum likelihood) against the Cramér-Rao bound, mdof SRIM and OKID-ERA.

The issue-12 experiment: an 8-DOF chain (m = 100 kg, k = 36 N/m; modal damping 2-7 %
plus a grounded dashpot at DOF 1, so the damping is non-proportional), one white random
force held over each sample at the tip, accelerations at all 8 DOFs, 4800 samples at
dt = 0.5 s, output noise 1 % and 5 % of each channel's RMS, independent noise seeds on
one force record. For every fit: the worst relative error of the modal frequencies
|lambda| over the 8 modes, the worst absolute error of the damping ratios, and the
relative Frobenius errors of M^-1 K and M^-1 C (SRIM and ERA give no physical matrices).
The bound's row: the median of the worst errors of Gaussian draws with the Cramér-Rao
standard deviations (modes treated as independent), and the bound's rms relative error
of M^-1 K and M^-1 C.

SRIM's horizon is tuned (20, 40, 80) on the first 5 seeds and then run on every seed;
OKID-ERA only with `comparison(..., era=True)` (over 5 minutes per fit here).

Calibration (second table): a 3-DOF chain, 600 samples, 1 % noise, many independent
trials of one vmapped, jitted OutputError: the Monte Carlo spread of each modal frequency
and damping ratio against the bound, the mean reported standard error, the bias in units
of its standard error, how often the reported 95 % interval covers the truth, and the
all-parameter check mean(e^T F e)/P (1 when the covariance equals the bound).
`profile()` splits one fit's CPU time into the subspace start and the Gauss-Newton part.

Sections run separately: `python bench_output_error.py --comparison 20`,
`--calibration 500`, `--profile`.

Times: wall-clock and process CPU seconds per fit after compilation, medians over the
seeds, on a shared 2-core CPU (other jobs' load inflates wall time several-fold; the CPU
seconds, and the ratio between tools measured in one run, are the figures to read).
"""

import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.linalg as sla  # noqa: E402

import jaxvib as jv  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # bench_subspace (peers)

DT = 0.5
M_SAMPLES = 4800
ORDER = 16


def chain8():
    base = jv.systems.spring_mass_chain(8, m=100.0, k=36.0, c=0.0, B=np.eye(8)[:, 7:])
    M, K = np.asarray(base.M), np.asarray(base.K)
    w2, E = sla.eigh(K, M)
    C = M @ E @ np.diag(2 * np.linspace(0.02, 0.07, 8) * np.sqrt(w2)) @ E.T @ M
    C[0, 0] += 3.0  # grounded dashpot at DOF 1: non-proportional damping
    return jv.StructuralModel(M, (C + C.T) / 2, K, base.B)


def _record(model, m, key):
    ts = jnp.arange(m) * DT
    u = jax.random.normal(jax.random.key(key), (m, model.r))
    rec = jv.simulate(
        model, jv.Sampled(ts, u, interpolation="zoh"), ts, simulator=jv.ZeroOrderHold()
    )
    return jv.measure(rec, quantities=("a", "f"))


def _modal(lam):
    lam = np.asarray(lam)
    up = lam[lam.imag > 0]
    up = up[np.argsort(np.abs(up))]
    return np.abs(up), -up.real / np.abs(up)


def _errors(w, z, w0, z0):
    if w.shape != w0.shape:
        return np.inf, np.inf
    return float(np.max(np.abs(w - w0) / w0)), float(np.max(np.abs(z - z0)))


def _discrete_to_continuous(A):
    mu = np.linalg.eigvals(A).astype(complex)
    return np.log(mu) / DT


def _srim(rec, horizon):
    from mdof import realize

    A, _, _, _ = realize.srim(
        np.asarray(rec.f).T, np.asarray(rec.a).T, horizon=horizon, order=ORDER, threads=1
    )
    return _discrete_to_continuous(A)


def _okid_era(rec, horizon):
    import mdof

    A, _, _, _ = mdof.sysid(
        np.asarray(rec.f).T,
        np.asarray(rec.a).T,
        method="okid-era",
        order=ORDER,
        horizon=horizon,
    )
    return _discrete_to_continuous(A)


def _okid_era_row(recs, level, w0, z0, tune):
    """mdof OKID-ERA in the peer venv (bench_subspace's: `JAXVIB_PEER_VENV`, numpy BLAS on
    one thread), its Markov-parameter count tuned (60, 120; horizon = half) on the first
    `tune` seeds by median worst frequency error, then run on every seed. Modes are
    matched to the true ones by nearest frequency (bench_subspace.errors)."""
    import bench_subspace as bs

    py, note = bs.peer_python()
    if py is None:
        return f"| {level:.0%} | mdof OKID-ERA | skipped: {note} | | | | | |"
    u = np.stack([np.asarray(r.f) for r in recs])
    y = np.stack([np.asarray(r.a) for r in recs])
    grid = [{"tool": "mdof OKID-ERA", "setting": st} for st in bs.GRIDS["mdof OKID-ERA"]]
    out, fail = bs.run_peers(py, u[:tune], y[:tune], DT, ORDER, grid)
    if out is None:
        return f"| {level:.0%} | mdof OKID-ERA | failed: {fail} | | | | | |"

    def score(lam_rows):
        return [bs.errors(lam, w0, z0)[:2] for lam in lam_rows]

    med = [_median_row(score(out[f"lam_{c}"]))[0] for c in range(len(grid))]
    best = grid[int(np.argmin(med))]
    out, fail = bs.run_peers(py, u, y, DT, ORDER, [best])
    if out is None:
        return f"| {level:.0%} | mdof OKID-ERA | failed: {fail} | | | | | |"
    pm = _median_row(score(out["lam_0"]))
    st = best["setting"]
    return (
        f"| {level:.0%} | mdof OKID-ERA (order {ORDER}, {st['markov']} Markov parameters, "
        f"horizon {st['horizon']}; peer venv) | {_fmt(pm[0])} | {_fmt(pm[1])} | n/a | n/a | "
        f"{np.nanmedian(out['wall_0']):.3g} / {np.nanmedian(out['cpu_0']):.3g} | {len(recs)} |"
    )


def _sign_test(k: int, n: int) -> float:
    """Two-sided sign-test p-value of k successes in n fair trials."""
    from math import comb

    tail = sum(comb(n, i) for i in range(min(k, n - k) + 1)) / 2**n
    return min(1.0, 2 * tail)


def _paired(oe, peer, name: str) -> str:
    """Seed-by-seed comparison of OutputError's worst errors with a peer's."""
    a, b = np.asarray(oe, dtype=float)[:, :2], np.asarray(peer, dtype=float)[:, :2]
    n = a.shape[0]
    parts = []
    for k, what in enumerate(("frequency", "damping")):
        wins = int(np.sum(a[:, k] < b[:, k]))
        ratio = float(np.median(a[:, k] / b[:, k]))
        parts.append(
            f"{what}: OutputError smaller on {wins} of {n} seeds (sign test p = "
            f"{_sign_test(wins, n):.2f}, median per-seed ratio {ratio:.2f})"
        )
    return f"paired vs {name}, " + "; ".join(parts)


def _median_row(rows):
    a = np.asarray(rows, dtype=float)
    return [float(np.median(a[:, k])) for k in range(a.shape[1])]


def _fmt(x):
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.2e}"


def comparison(
    seeds: int, levels=(0.01, 0.05), quick: bool = False, era: bool = False, tune: int = 5
) -> str:
    model = chain8()
    ref = jv.StateSpaceModel.from_structural(model)
    w0, z0 = _modal(model.eigenvalues())
    clean = _record(model, M_SAMPLES, key=0)
    fit = jax.jit(lambda r: jv.identify(r, jv.OutputError(), throw=False))
    lines = [
        "| noise | method | median worst rel. freq. error | median worst damping error | "
        "median M^-1K rel. error | median M^-1C rel. error | wall / CPU s per fit | fits |",
        "|---|---|---|---|---|---|---|---|",
    ]
    notes = []
    for level in levels:
        noise = jv.GaussianNoise(relative=level, on=("a",))
        crb = jv.cramer_rao(model, clean.f, clean.t, noise=noise)
        rng = np.random.default_rng(0)
        draws_w = rng.normal(size=(4000, 8)) * np.asarray(crb.frequency_std) / w0
        draws_z = rng.normal(size=(4000, 8)) * np.asarray(crb.damping_std)
        crb_row = [
            float(np.median(np.max(np.abs(draws_w), axis=1))),
            float(np.median(np.max(np.abs(draws_z), axis=1))),
            float(crb.relative_std("MinvK")),
            float(crb.relative_std("MinvC")),
        ]
        recs = [noise(clean, key=jax.random.key(100 + s)) for s in range(seeds)]
        jax.block_until_ready(fit(recs[0]).model.MinvK)  # compile
        oe, oe_t, oe_c, ok = [], [], [], 0
        failed, its, jacs = [], [], []
        for rec in recs:
            t0, c0 = time.perf_counter(), time.process_time()
            sol = fit(rec)
            jax.block_until_ready(sol.model.MinvK)
            oe_t.append(time.perf_counter() - t0)
            oe_c.append(time.process_time() - c0)
            code = int(sol.result._value)
            ok += int(code == jv.RESULTS.successful._value)
            if code != jv.RESULTS.successful._value:
                failed.append(f"seed {len(oe)}: {jv.RESULTS._index_to_message[code][:40]}")
            its.append(int(sol.stats["iterations"]))
            jacs.append(int(sol.stats["jacobians"]))
            w, z = _modal(sol.model.eigenvalues())
            ew, ez = _errors(w, z, w0, z0)
            eK = float(np.linalg.norm(sol.model.MinvK - ref.MinvK) / np.linalg.norm(ref.MinvK))
            eC = float(np.linalg.norm(sol.model.MinvC - ref.MinvC) / np.linalg.norm(ref.MinvC))
            oe.append([ew, ez, eK, eC])
        peers = {}
        tools = [("mdof SRIM", _srim, (40,) if quick else (20, 40, 80))]
        if era:  # in-process OKID-ERA with mdof's defaults took over 5 minutes per fit
            tools.append(("mdof OKID-ERA", _okid_era, (40,)))
        for name, fn, grid in tools:
            # "Tuned": the horizon with the smallest median worst frequency error on the
            # first `tune` seeds; that horizon is then run on every seed.
            def run_peer(h, subset, fn=fn):
                errs, times, cpus = [], [], []
                for rec in subset:
                    try:
                        t0, c0 = time.perf_counter(), time.process_time()
                        lam = fn(rec, h)
                        times.append(time.perf_counter() - t0)
                        cpus.append(time.process_time() - c0)
                        w, z = _modal(lam)
                        errs.append(list(_errors(w, z, w0, z0)))
                    except Exception:  # noqa: BLE001 - a failing setting is skipped
                        errs.append([np.inf, np.inf])
                return errs, times, cpus

            scores = {h: _median_row(run_peer(h, recs[:tune])[0])[0] for h in grid[1:]}
            scores[grid[0]] = _median_row(run_peer(grid[0], recs[:tune])[0])[0] if scores else 0.0
            h = min(scores, key=scores.get)
            errs, times, cpus = run_peer(h, recs)
            tm = (float(np.median(times)), float(np.median(cpus))) if times else (np.nan,) * 2
            peers[name] = (_median_row(errs), tm, h)
            notes.append(f"{level:.0%}: {_paired(oe, errs, name)}.")
        lines.append(
            f"| {level:.0%} | Cramér-Rao bound | {_fmt(crb_row[0])} | {_fmt(crb_row[1])} | "
            f"{_fmt(crb_row[2])} | {_fmt(crb_row[3])} | | |"
        )
        med = _median_row(oe)
        lines.append(
            f"| {level:.0%} | jaxvib OutputError (default start) | {_fmt(med[0])} | "
            f"{_fmt(med[1])} | {_fmt(med[2])} | {_fmt(med[3])} | "
            f"{np.median(oe_t):.3g} / {np.median(oe_c):.3g} | "
            f"{ok}/{seeds} successful |"
        )
        notes.append(
            f"{level:.0%}: OutputError iterations per fit median {np.median(its):.0f} "
            f"(range {min(its)}-{max(its)}), sensitivity evaluations median "
            f"{np.median(jacs):.0f} (range {min(jacs)}-{max(jacs)}); CPU s per fit range "
            f"{min(oe_c):.2f}-{max(oe_c):.2f}"
            + (f"; not successful: {', '.join(failed)}" if failed else "")
            + "."
        )
        lines.append(
            f"| {level:.0%} | OutputError / bound | {med[0] / crb_row[0]:.2f}x | "
            f"{med[1] / crb_row[1]:.2f}x | {med[2] / crb_row[2]:.2f}x | "
            f"{med[3] / crb_row[3]:.2f}x | | |"
        )
        for name, (pm, pt, h) in peers.items():
            lines.append(
                f"| {level:.0%} | {name} (order {ORDER}, horizon {h}) | {_fmt(pm[0])} | "
                f"{_fmt(pm[1])} | n/a | n/a | {pt[0]:.3g} / {pt[1]:.3g} | {seeds} |"
            )
        if "--no-okid-era" not in sys.argv:
            lines.append(_okid_era_row(recs, level, w0, z0, tune))
    return "\n".join(lines + [""] + notes)


def calibration(trials: int, m: int = 600, chunk: int = 50) -> str:
    model = jv.systems.spring_mass_chain(
        3, m=[1.0, 1.5, 0.8], k=[40.0, 30.0, 25.0], c=[0.3, 0.8, 0.2], B=np.eye(3)[:, 2:]
    )
    ts = jnp.arange(m) * 0.05
    u = jax.random.normal(jax.random.key(3), (m, 1))
    rec = jv.simulate(
        model, jv.Sampled(ts, u, interpolation="zoh"), ts, simulator=jv.ZeroOrderHold()
    )
    clean = jv.measure(rec, quantities=("a", "f"))
    noise = jv.GaussianNoise(relative=0.01, on=("a",))
    crb = jv.cramer_rao(model, clean.f, ts, noise=noise)
    w0, z0 = np.asarray(crb.frequencies), np.asarray(crb.damping_ratios)

    @jax.jit
    @jax.vmap
    def run(key):
        sol = jv.identify(noise(clean, key=key), jv.OutputError(), throw=False)
        U = sol.uncertainty
        return (
            sol.result._value,
            U.theta,
            U.frequencies,
            U.frequency_std,
            U.damping_ratios,
            U.damping_std,
        )

    # Independent noise draws, vmapped in chunks (one compilation).
    keys = jax.random.split(jax.random.key(12), trials)
    t0 = time.perf_counter()
    parts = [[np.asarray(q) for q in run(keys[i : i + chunk])] for i in range(0, trials, chunk)]
    elapsed = time.perf_counter() - t0
    codes, theta, w, sw, z, sz = (np.concatenate(c) for c in zip(*parts, strict=True))
    good = codes == jv.RESULTS.successful._value
    theta, w, sw, z, sz = theta[good], w[good], sw[good], z[good], sz[good]
    N = int(good.sum())
    P = theta.shape[1]
    F = np.linalg.inv(np.asarray(crb.covariance)[:P, :P])
    e = theta - np.asarray(crb.theta)
    maha = float(np.mean(np.einsum("ip,pq,iq->i", e, F, e)) / P)
    z95 = 1.959964
    lines = [
        f"{N}/{trials} trials successful (compile + run {elapsed:.0f} s wall).",
        "",
        "| mode | quantity | true value | Monte Carlo std / bound | variance / bound | "
        "mean reported std / bound | bias / its standard error | 95 % CI coverage |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for i in range(3):
        for name, est, se, true, b in (
            ("frequency (rad/s)", w, sw, w0, crb.frequency_std),
            ("damping ratio", z, sz, z0, crb.damping_std),
        ):
            b = float(b[i])
            sd = est[:, i].std(ddof=1)
            bias_t = (est[:, i].mean() - true[i]) / (sd / np.sqrt(N))
            cover = np.mean(np.abs(est[:, i] - true[i]) <= z95 * se[:, i])
            lines.append(
                f"| {i + 1} | {name} | {true[i]:.4f} | {sd / b:.3f} | {(sd / b) ** 2:.3f} | "
                f"{se[:, i].mean() / b:.3f} | {bias_t:+.2f} | {cover:.1%} |"
            )
    lo, hi = (float(v) / N for v in _binom_band(N))
    lines += [
        "",
        f"All {P} model parameters (M^-1K, M^-1C, D1) at once: mean of e^T F e / P = "
        f"{maha:.3f} (1 when the covariance equals the bound; sampling range "
        f"+-{3 * np.sqrt(2 / (P * N)):.3f} at 3 sigma). Coverage of a correct 95 % "
        f"interval with {N} trials lies in {lo:.1%}-{hi:.1%} (99.9 % binomial range).",
    ]
    return "\n".join(lines)


def _binom_band(n, p=0.95, tail=5e-4):
    from scipy import stats

    return stats.binom.ppf(tail, n, p), stats.binom.isf(tail, n, p)


def profile(level: float = 0.01) -> str:
    """Where one 4800-sample fit's time goes: the subspace start, the Gauss-Newton passes
    and the final Fisher information / uncertainty, each jitted and timed after compiling."""
    model = chain8()
    clean = _record(model, M_SAMPLES, key=0)
    rec = jv.GaussianNoise(relative=level, on=("a",))(clean, key=jax.random.key(100))
    start = jax.jit(lambda r: jv.Subspace(physical=True).fit(r).model)
    s0 = start(rec)
    full = jax.jit(lambda r: jv.identify(r, jv.OutputError(), throw=False))
    warm = jax.jit(lambda r, m0: jv.identify(r, jv.OutputError(initial=m0), throw=False))
    srim_t = []

    def timed(f, *a):
        jax.block_until_ready(jax.tree_util.tree_leaves(f(*a)))
        out = []
        for _ in range(3):
            c0 = time.process_time()
            res = f(*a)
            jax.block_until_ready(jax.tree_util.tree_leaves(res))
            out.append(time.process_time() - c0)
        return min(out), res

    t_start, _ = timed(start, rec)
    t_full, sol = timed(full, rec)
    t_warm, _ = timed(warm, rec, s0)
    for _ in range(3):
        c0 = time.process_time()
        _srim(rec, 40)
        srim_t.append(time.process_time() - c0)
    it = int(sol.stats["iterations"])
    # One sensitivity evaluation (per-channel normal equations) and one residual evaluation
    # at the start, as the default iteration does them.
    from jaxvib._identify import output_error as oe

    ident = jv.OutputError()
    S, sensors, q = ident._setup([rec])
    d = ident._data([rec], q, S.r)
    th0 = S.pack(s0)
    scale = jnp.concatenate([oe._block_scale(S, th0), oe._state_scale(S, sensors, th0, d)])
    z0 = jnp.concatenate([th0, jnp.zeros(2 * S.n)]) / scale
    prob = oe._Problem(S, sensors, d, scale, True, 100)
    t_lin, _ = timed(jax.jit(prob.linearise), z0)
    t_ref, _ = timed(jax.jit(prob.linearise_reference), z0)
    t_err, _ = timed(jax.jit(prob.errors), z0)
    return (
        f"One sensitivity evaluation (blockwise tangent recursion into per-channel normal "
        f"equations) {t_lin:.3f} s CPU, the same by a stored forward-mode Jacobian "
        f"(jax.jacfwd + einsum) {t_ref:.3f} s, one residual evaluation {t_err:.4f} s; "
        f"the fit used {int(sol.stats['jacobians'])} sensitivity evaluations. "
    ) + (
        f"Profile of one fit at {level:.0%} noise (process CPU s, best of 3): whole "
        f"OutputError {t_full:.2f} s ({it} Gauss-Newton iterations); its subspace start alone "
        f"{t_start:.2f} s; OutputError from that start (Gauss-Newton + Fisher information + "
        f"uncertainty) {t_warm:.2f} s; mdof SRIM (horizon 40) {min(srim_t):.2f} s."
    )


def main(quick: bool = False) -> str:
    seeds = 4 if quick else 20
    trials = 100 if quick else 500
    out = [
        "## Output error (issue 12): OutputError vs the Cramér-Rao bound, mdof SRIM, OKID-ERA",
        "",
        f"8-DOF chain, 1 white ZOH force at the tip, accelerations at all DOFs, {M_SAMPLES} "
        f"samples, {seeds} noise seeds per level.",
        "",
        comparison(seeds, quick=quick),
        "",
        profile(),
        "",
        f"Calibration: 3-DOF chain, accelerations, 600 samples, 1 % noise, {trials} trials.",
        "",
        calibration(trials),
    ]
    return "\n".join(out)


if __name__ == "__main__":
    if "--calibration" in sys.argv:
        print(calibration(int(sys.argv[-1])))
    elif "--profile" in sys.argv:
        print(profile())
    elif "--comparison" in sys.argv:
        print(comparison(int(sys.argv[-1]), quick="--quick" in sys.argv))
    else:
        print(main(quick="--quick" in sys.argv))
