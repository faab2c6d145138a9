"""Chebyshev identification from accelerations against the least-squares identifiers fed
the same accelerations plus trapezoid-integrated velocities and displacements.

Cases: the spring-mass chain with eight harmonic forces and the plane truss with eight
swept sines, both from a nonzero initial state, accelerations corrupted by Gaussian noise
(relative RMS 0, 0.1% and 1%, fixed keys). Baselines: `StateSpace` and
`ConfigurationSpace` on x, v from cumulative trapezoidal integration of the noisy
accelerations, started from the TRUE x0, v0 (an advantage the Chebyshev identifier does
not get: it estimates them); and, as a reference, `StateSpace` with the exact x, v (only
the accelerations noisy). Errors are medians over the keys of ||E - T|| / ||T|| for
M^-1 K and M^-1 C. Times are per identification (jitted, after warm-up, best of the
repetitions), as ratios to Chebyshev in the same run.
"""

import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxvib as jv


def _cumtrapz(y, t):
    dt = jnp.diff(t)[:, None]
    steps = 0.5 * dt * (y[1:] + y[:-1])
    return jnp.concatenate([jnp.zeros((1, y.shape[1])), jnp.cumsum(steps, axis=0)])


def _cases(quick: bool):
    rng = np.random.default_rng(0)
    chain = jv.systems.spring_mass_chain()
    cases = [
        (
            "chain, 8 harmonic",
            chain,
            jv.Harmonic(jnp.ones(8), jnp.linspace(0.2, 1.3, 8), np.linspace(0, 3, 8)),
            60.0,
            1001,
        )
    ]
    if not quick:
        sweep = jv.SweptSine(
            jnp.ones(8),
            rng.uniform(0.05, 0.4, 8),
            rng.uniform(1.0, 1.6, 8),
            40.0,
            rng.uniform(0, 2 * np.pi, 8),
        )
        cases.append(("truss, 8 swept sines", jv.systems.plane_truss(), sweep, 40.0, 1201))
    return cases


def _errors(model, ref):
    if isinstance(model, jv.StructuralModel):
        K = np.linalg.solve(np.asarray(model.M), np.asarray(model.K))
        C = np.linalg.solve(np.asarray(model.M), np.asarray(model.C))
    else:
        K, C = np.asarray(model.MinvK), np.asarray(model.MinvC)
    e = lambda a, b: float(np.linalg.norm(a - b) / np.linalg.norm(b))
    return e(K, np.asarray(ref.MinvK)), e(C, np.asarray(ref.MinvC))


def _time(fn, reps: int) -> float:
    # Best of `reps` single calls: the least disturbed by other load on a shared machine.
    jax.block_until_ready(fn())
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def main(quick: bool = False) -> str:
    levels = (0.0, 0.01) if quick else (0.0, 0.001, 0.01)
    keys = 2 if quick else 5
    methods = (
        "Chebyshev (a, f)",
        "StateSpace (trapz)",
        "ConfigurationSpace (trapz)",
        "StateSpace (exact x, v)",
    )
    rows, timing = [], []
    rng = np.random.default_rng(1)
    for label, model, exc, T, m in _cases(quick):
        x0, v0 = 0.1 * rng.normal(size=model.n), 0.1 * rng.normal(size=model.n)
        rec = jv.simulate(model, exc, jnp.linspace(0.0, T, m), x0=x0, v0=v0)
        ref = jv.StateSpaceModel.from_structural(model)
        for sigma in levels:
            errs = {k: [] for k in methods}
            degrees = []
            for k in range(keys if sigma > 0 else 1):
                noisy = rec
                if sigma > 0:
                    noisy = jv.GaussianNoise(relative=sigma, on=("a",))(rec, key=jax.random.key(k))
                acc = jv.measure(noisy, quantities=("a", "f"))
                v = v0[None, :] + _cumtrapz(noisy.a, noisy.t)
                x = x0[None, :] + _cumtrapz(v, noisy.t)
                trap = jv.TimeRecord(t=noisy.t, x=x, v=v, a=noisy.a, f=noisy.f, B=noisy.B)
                exact = jv.TimeRecord(t=noisy.t, x=rec.x, v=rec.v, a=noisy.a, f=noisy.f, B=noisy.B)
                runs = {
                    methods[0]: (acc, jv.Chebyshev()),
                    methods[1]: (trap, jv.StateSpace()),
                    methods[2]: (trap, jv.ConfigurationSpace()),
                    methods[3]: (exact, jv.StateSpace()),
                }
                for name, (data, ident) in runs.items():
                    sol = jv.identify(data, ident, throw=False)
                    errs[name].append(_errors(sol.model, ref))
                    if name == methods[0]:
                        degrees.append(int(sol.stats["degree"]))
                if sigma == 0 and not timing_done(timing, label):
                    ts = {
                        name: _time(
                            lambda d=d, i=i: jv.identify(d, i, throw=False).model,
                            5 if quick else 20,
                        )
                        for name, (d, i) in runs.items()
                    }
                    timing.append((label, ts))
            med = {k: np.median(np.asarray(v), axis=0) for k, v in errs.items()}
            rows.append((label, sigma, int(np.median(degrees)), med))
    out = ["## Chebyshev identification vs integrated-signal baselines", ""]
    out.append(
        "Relative errors of M^-1 K / M^-1 C (median over noise keys); noise on the "
        "accelerations only. Baselines integrate the noisy accelerations by the trapezoid "
        "rule from the true initial state; the last column has the exact x, v."
    )
    out.append("")
    out.append("| case | noise | Chebyshev degree | " + " | ".join(methods) + " |")
    out.append("|---|---|---|" + "---|" * len(methods))
    for label, sigma, deg, med in rows:
        cells = " | ".join(f"{med[k][0]:.2e} / {med[k][1]:.2e}" for k in methods)
        out.append(f"| {label} | {sigma:.1%} | {deg} | {cells} |")
    out.append("")
    out.append(
        "Time per identification (best of the repetitions), ratio to Chebyshev (same run, jitted, after warm-up):"
    )
    out.append("")
    out.append("| case | Chebyshev (ms) | " + " | ".join(methods[1:]) + " |")
    out.append("|---|---|" + "---|" * (len(methods) - 1))
    for label, ts in timing:
        base = ts[methods[0]]
        cells = " | ".join(f"{ts[k] / base:.2f}" for k in methods[1:])
        out.append(f"| {label} | {1e3 * base:.1f} | {cells} |")
    return "\n".join(out)


def timing_done(timing, label) -> bool:
    return any(t[0] == label for t in timing)


if __name__ == "__main__":
    print(main())
