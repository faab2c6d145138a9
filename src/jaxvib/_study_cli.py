"""`jaxvib study CONFIG.toml`: run a Monte Carlo study described in TOML (composes the
public API only). See `examples/studies/*.toml` for documented configurations."""

import json
import sys
import time
import tomllib
from pathlib import Path

_EXCITATIONS = ("Harmonic", "BangBang", "Multisine")


def _excitation(jv, model, spec: dict):
    import numpy as np

    kind = spec.get("kind", "BangBang")
    if kind not in _EXCITATIONS:
        raise SystemExit(f"[excitation] kind must be one of {_EXCITATIONS}, got {kind!r}")
    r = model.r
    wmax = float(np.max(np.asarray(model.natural_frequencies())))
    lo, hi = spec.get("band", [0.2, 0.9])  # fractions of the highest natural frequency
    amp = np.broadcast_to(np.asarray(spec.get("amplitudes", 1.0), float), (r,))
    if kind == "Multisine":
        L = int(spec.get("lines", 12))
        rng = np.random.default_rng(int(spec.get("seed", 0)))
        omegas = np.asarray(spec.get("omega", np.linspace(lo, hi, L) * wmax), float)
        return jv.Multisine(
            amp[:, None] * rng.normal(size=(r, omegas.size)),
            omegas,
            rng.uniform(0, 2 * np.pi, (r, omegas.size)),
        )
    omega = np.asarray(spec.get("omega", np.linspace(lo, hi, r) * wmax), float)
    phases = np.asarray(spec.get("phases", np.linspace(0.0, 5.0, r)), float)
    return getattr(jv, kind)(amp, omega, phases)


def build(config: dict):
    """(study, monte-carlo options, grid axes) from a parsed TOML configuration."""
    import jax.numpy as jnp

    import jaxvib as jv

    mspec = config.get("model", {})
    name = mspec.get("system", "spring_mass_chain")
    if name not in jv.systems.__all__:
        raise SystemExit(f"[model] system must be one of {jv.systems.__all__}, got {name!r}")
    model = getattr(jv.systems, name)(**mspec.get("args", {}))
    samp = config.get("sampling", {})
    dt, duration = float(samp.get("dt", 0.1)), float(samp.get("duration", 200.0))
    ts = jnp.linspace(0.0, duration, int(round(duration / dt)) + 1)
    sim = {"ZeroOrderHold": jv.ZeroOrderHold(), "Diffrax": jv.Diffrax()}[
        samp.get("simulator", "ZeroOrderHold")
    ]
    nspec = dict(config.get("noise", {"relative": 0.01}))
    on = tuple(nspec.pop("on", ("x", "v", "a")))
    noise = jv.GaussianNoise(on=on, **nspec)
    ispec = dict(config.get("identifier", {}))
    kind = ispec.pop("kind", "ConfigurationSpace")
    from ._identify import registry

    # Every identifier with a cli_name, by class name or by cli_name.
    known = {c.__name__: c for c in registry().values()} | registry()
    if kind not in known:
        raise SystemExit(f"[identifier] kind must be one of {sorted(known)}, got {kind!r}")
    identifier = known[kind](**ispec)
    excs = config.get("excitation", {})
    excitation = _excitation(jv, model, excs)
    study = jv.Study(
        model=model, excitation=excitation, ts=ts, noise=noise, identifier=identifier, simulator=sim
    )
    s = config.get("study", {})
    # `sampler` (the TOML key `method` is the older spelling)
    opts = {
        "trials": int(s.get("trials", 1000)),
        "sampler": s.get("sampler", s.get("method", "auto")),
    }
    if "chunk_size" in s:
        opts["chunk_size"] = int(s["chunk_size"])
    grid = {
        k: config.get("grid", {})[k]
        for k in ("noise_levels", "sampling_intervals", "record_lengths")
        if k in config.get("grid", {})
    }
    if "excitations" in config.get("grid", {}):
        grid["excitations"] = [_excitation(jv, model, e) for e in config["grid"]["excitations"]]
    return study, opts, grid, int(s.get("seed", 0))


def run(args) -> int:
    config = tomllib.loads(Path(args.config).read_text())
    import jaxvib as jv

    devices = config.get("study", {}).get("devices")
    if devices:
        jv.use_host_devices(int(devices))  # before any JAX computation
    import jax
    import numpy as np

    study, opts, grid, seed = build(config)
    if args.trials:
        opts["trials"] = args.trials
    out = Path(args.out or Path(args.config).with_suffix(""))
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    sw = jv.sweep(study, key=jax.random.key(seed), path=out / "chunks", **opts, **grid)
    seconds = time.perf_counter() - t0
    arrays = {}
    for i, res in enumerate(sw.results):
        arrays[f"point{i}_eigenvalues"] = res.eigenvalues
        arrays[f"point{i}_result"] = res.result
        for nm, v in res.errors.items():
            arrays[f"point{i}_error_{nm}"] = v
    np.savez(out / "results.npz", **arrays)
    from ._study._summary import to_jsonable

    summary = {
        "config": config,
        "seconds": seconds,
        "devices": len(jax.devices()),
        "points": [
            {"settings": p, "method": r.method, "summary": to_jsonable(r.summary)}
            for p, r in zip(sw.points, sw.results, strict=True)
        ],
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    _plots(sw, out)
    n = sum(r.trials for r in sw.results)
    print(
        f"{n} trials in {seconds:.1f} s ({n / seconds:,.0f} trials/s) on "
        f"{len(jax.devices())} device(s); results in {out}/"
    )
    for p, r in zip(sw.points, sw.results, strict=True):
        med = {k: float(v["quantiles"][2]) for k, v in r.summary["matrix_relative_error"].items()}
        print(
            f"  {p or 'study'}: median relative errors "
            + ", ".join(f"{k} {v:.3g}" for k, v in med.items())
            + f"; {r.summary['successful']}/{r.trials} successful"
        )
    return 0


def _plots(sw, out: Path) -> None:
    try:
        from .plotting._study import save_study_figures

        save_study_figures(sw, out)
    except ImportError:
        print("matplotlib not installed (pip install 'jaxvib[plot]'): no plots", file=sys.stderr)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "study",
        help="run a Monte Carlo noise/sampling study from a TOML file",
        description="Run the Monte Carlo study described in CONFIG.toml (see "
        "examples/studies/): writes results.npz, summary.json and plots into --out; "
        "finished chunks are saved as they complete, so an interrupted run resumes.",
    )
    p.add_argument("config", help="path to the TOML configuration")
    p.add_argument("--out", help="output folder (default: the config path without .toml)")
    p.add_argument("--trials", type=int, help="override [study] trials")
    p.set_defaults(func=run)
