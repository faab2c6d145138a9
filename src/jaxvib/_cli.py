"""The `jaxvib` command line. It only composes the public API; no numerics live here."""

import argparse
import sys
import time


def _cmd_reproduce(args) -> int:
    from ._reproduce import SECTIONS

    names = args.section or list(SECTIONS)
    unknown = [s for s in names if s not in SECTIONS]
    if unknown:
        print(f"unknown section(s) {unknown}; choose from {list(SECTIONS)}", file=sys.stderr)
        return 2
    failed = []
    for name in names:
        t0 = time.perf_counter()
        report = SECTIONS[name]()
        print(report.render())
        print(f"({name}: {time.perf_counter() - t0:.1f} s)\n")
        if not report.ok:
            failed.append(name)
    if failed:
        print(f"FAILED: sections {', '.join(failed)} disagree with the paper.", file=sys.stderr)
        return 1
    print(f"All {len(names)} sections agree with the paper within their stated tolerances.")
    return 0


def _methods() -> dict:
    """`jaxvib identify --method NAME`: every identifier class with a `cli_name` (the
    identifier contract; adding an identifier adds its method here)."""
    from ._identify import registry

    return registry()


def _jsonable(k, v):
    import numpy as np

    v = np.asarray(v)
    if np.iscomplexobj(v):
        return {"real": v.real.tolist(), "imag": v.imag.tolist()}
    if v.ndim:
        return v.tolist()
    if k == "rank" or np.issubdtype(v.dtype, np.integer):
        return int(v)
    # NaN means "not applicable" (e.g. residual_ratio without a given noise): JSON null.
    return float(v) if np.isfinite(v) else None


def _make_identifier(cls, args):
    import dataclasses

    options = {}
    if args.symmetric:
        if "symmetric" not in {f.name for f in dataclasses.fields(cls)}:
            which = [
                name
                for name, c in _methods().items()
                if "symmetric" in {f.name for f in dataclasses.fields(c)}
            ]
            raise ValueError(
                "--symmetric applies only to --method " + " / --method ".join(which) + "."
            )
        options["symmetric"] = True
    noise = _noise_option(args)
    if noise is not None:
        if "noise" not in {f.name for f in dataclasses.fields(cls)}:
            which = [
                name
                for name, c in _methods().items()
                if "noise" in {f.name for f in dataclasses.fields(c)}
            ]
            raise ValueError(
                "--noise-relative / --noise-absolute / --noise-estimate apply only to --method "
                + " / --method ".join(which)
                + "."
            )
        options["noise"] = noise
    return cls(**options)


def _noise_option(args):
    """The `noise=` of the bias-compensated least squares from the --noise-* flags."""
    from . import EstimatedNoise, GaussianNoise

    given = [
        f
        for f, v in (
            ("--noise-relative", args.noise_relative),
            ("--noise-absolute", args.noise_absolute),
            ("--noise-estimate", args.noise_estimate or None),
        )
        if v is not None
    ]
    if len(given) > 1:
        raise ValueError(f"give at most one of {', '.join(given)}.")
    on = tuple(q.strip() for q in args.noise_on.split(",") if q.strip())
    if args.noise_relative is not None:
        return GaussianNoise(relative=args.noise_relative, on=on)
    if args.noise_absolute is not None:
        return GaussianNoise(absolute=args.noise_absolute, on=on)
    if args.noise_estimate:
        return EstimatedNoise(on=on)
    return None


def identifier_noise(identifier):
    noise = getattr(identifier, "noise", None)
    if noise is None:
        return None
    d = {"model": type(noise).__name__, "on": list(noise.on)}
    for k in ("relative", "absolute"):
        if getattr(noise, k, None) is not None:
            d[k] = float(getattr(noise, k))
    return d


def _cmd_identify(args) -> int:
    import json
    import os

    import numpy as np

    from . import IdentificationError, identify, load_record

    if args.json:
        # Checked before the (possibly long) identification, so a typo costs nothing.
        folder = os.path.dirname(os.path.abspath(args.json))
        if os.path.isdir(args.json) or not os.path.isdir(folder):
            why = (
                "is a directory" if os.path.isdir(args.json) else f"folder {folder} does not exist"
            )
            print(
                f"jaxvib identify: error: --json {args.json}: {why}; give a file path in an "
                "existing folder.",
                file=sys.stderr,
            )
            return 2
    try:
        methods = _methods()
        if args.method not in methods:
            raise ValueError(f"unknown --method {args.method!r}; choose from {list(methods)}.")
        cls = methods[args.method]
        identifier = _make_identifier(cls, args)
        files = [args.file] + ([args.forced] if args.forced else [])
        records = [load_record(f, require=cls.cli_requires) for f in files]
    except (ValueError, ImportError) as e:  # a bad file, or a format's extra not installed
        print(f"jaxvib identify: error: {e}", file=sys.stderr)
        return 2
    data = records[0] if len(records) == 1 else tuple(records)
    try:
        sol = identify(data, identifier)
    except (ValueError, TypeError) as e:  # IdentificationError (numerical) or a structural problem
        kind = "not identifiable" if isinstance(e, IdentificationError) else "error"
        print(f"jaxvib identify: {kind}: {e}", file=sys.stderr)
        return 1 if isinstance(e, IdentificationError) else 2
    model = sol.model
    lam = np.asarray(model.eigenvalues())
    stats = {k: _jsonable(k, v) for k, v in sol.stats.items()}
    print(
        f"jaxvib identify {args.file} --method {args.method}"
        + (f" --forced {args.forced}" if args.forced else "")
        + (" --symmetric" if args.symmetric else "")
        + (
            f" --noise-relative {args.noise_relative}"
            if args.noise_relative is not None
            else f" --noise-absolute {args.noise_absolute}"
            if args.noise_absolute is not None
            else " --noise-estimate"
            if args.noise_estimate
            else ""
        )
    )
    parts = ["result: successful"]
    if "rank" in stats and "unknowns" in stats:
        parts.append(f"rank {stats['rank']} of {int(stats['unknowns'])} unknowns")
    if "condition_number" in stats:
        parts.append(f"condition number {stats['condition_number']:.4g}")
    if "residual_norm" in stats:
        parts.append(f"relative residual {stats['residual_norm']:.3g}")
    if "n_samples" in stats:
        parts.append(f"{int(stats['n_samples'])} samples")
    print("; ".join(parts))
    for rec in records:
        if rec.info is not None:
            print(rec.info.describe())
    matrices = {nm: np.asarray(v) for nm, v in identifier.estimates(sol).items()}
    for nm, mat in matrices.items():
        print(f"{nm} =\n{np.array2string(mat, precision=6, max_line_width=120)}")
    print("eigenvalues (rad/s):")
    for z in lam:
        print(f"  {z.real:+.8e} {z.imag:+.8e}j")
    w = np.asarray(model.natural_frequencies())
    print("natural frequencies (rad/s): " + " ".join(f"{x:.6f}" for x in w))
    ics = None
    if sol.initial_conditions is not None:
        ics = [np.asarray(q).tolist() for q in sol.initial_conditions]
        print("estimated initial displacement x0: " + " ".join(f"{q:.6g}" for q in ics[0]))
        print("estimated initial velocity v0:     " + " ".join(f"{q:.6g}" for q in ics[1]))
    errors = None
    unc = getattr(sol, "uncertainty", None)
    if unc is not None:
        errors = {
            "matrices": {nm: np.asarray(v).tolist() for nm, v in unc.matrix_std.items()},
            "eigenvalues": {
                "real": np.asarray(unc.eigenvalue_std).real.tolist(),
                "imag": np.asarray(unc.eigenvalue_std).imag.tolist(),
            },
            "modal_frequencies": np.asarray(unc.frequencies).tolist(),
            "modal_frequency_std": np.asarray(unc.frequency_std).tolist(),
            "damping_ratios": np.asarray(unc.damping_ratios).tolist(),
            "damping_ratio_std": np.asarray(unc.damping_std).tolist(),
            "noise_std": np.asarray(unc.noise_std).tolist(),
        }
        if bool(getattr(unc, "biased", False)):
            print("standard errors (biased: plain least squares on noisy regressors):")
        print("modal frequency |lambda| (rad/s) +- standard error, damping ratio +- s.e.:")
        for wq, sw, zq, sz in zip(
            errors["modal_frequencies"], errors["modal_frequency_std"],
            errors["damping_ratios"], errors["damping_ratio_std"], strict=True,
        ):
            print(f"  {wq:.8f} +- {sw:.2e}   {zq:.6f} +- {sz:.2e}")
    if args.json:
        out = {
            "file": str(args.file),
            "method": args.method,
            "symmetric": bool(args.symmetric),
            "result": "successful",
            "stats": stats,
            "matrices": {nm: m.tolist() for nm, m in matrices.items()},
            "eigenvalues": {"real": lam.real.tolist(), "imag": lam.imag.tolist()},
            "natural_frequencies": w.tolist(),
            "initial_conditions": None if ics is None else {"x0": ics[0], "v0": ics[1]},
            "noise": None if identifier_noise(identifier) is None else identifier_noise(identifier),
            "standard_errors": errors,
            "standard_errors_biased": None
            if unc is None
            else bool(getattr(unc, "biased", False)),
            "units": None if records[0].info is None else dict(records[0].info.units),
            "dofs": None if records[0].info is None else list(records[0].info.dofs),
        }
        if args.forced:
            out["forced"] = str(args.forced)
        try:
            with open(args.json, "w") as fh:
                json.dump(out, fh, indent=2)
        except OSError as e:
            print(
                f"jaxvib identify: error: --json {args.json}: cannot write ({e}).", file=sys.stderr
            )
            return 2
        print(f"wrote {args.json}")
    return 0


def _cmd_modes(args) -> int:
    import json

    import numpy as np

    from . import Subspace, load_record, stabilisation_diagram

    try:
        record = load_record(args.file, require=("f",))
        lo, hi = args.orders
        if lo < 2 or hi <= lo:
            raise ValueError(f"--orders LOW HIGH needs 2 <= LOW < HIGH, got {lo} {hi}.")
        orders = list(range(lo + lo % 2, hi + 1, 2))
        diagram = stabilisation_diagram(record, orders, Subspace(horizon=args.horizon))
    except (ValueError, TypeError) as e:
        print(f"jaxvib modes: error: {e}", file=sys.stderr)
        return 2
    w = np.asarray(diagram.frequencies)
    z = np.asarray(diagram.damping_ratios)
    cnt = np.asarray(diagram.counts)
    print(f"jaxvib modes {args.file}: orders {orders[0]}..{orders[-1]}, {w.size} stable modes")
    print(f"{'mode':>4} {'f (Hz)':>12} {'omega (rad/s)':>14} {'zeta':>10} {'orders':>7}")
    for k in range(w.size):
        print(f"{k + 1:>4} {w[k] / (2 * np.pi):>12.6g} {w[k]:>14.6g} {z[k]:>10.4g} {cnt[k]:>7d}")
    if args.plot:
        from .plotting import plot_stabilisation

        ax = plot_stabilisation(diagram)
        ax.figure.savefig(args.plot, dpi=120, bbox_inches="tight")
        print(f"wrote {args.plot}")
    if args.json:
        out = {
            "file": str(args.file),
            "orders": orders,
            "frequencies_rad_s": w.tolist(),
            "damping_ratios": z.tolist(),
            "counts": cnt.tolist(),
        }
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
        print(f"wrote {args.json}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxvib",
        description="Identify mass, damping and stiffness of vibrating structures (JAX).",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser(
        "reproduce",
        help="reproduce the paper's tables and examples; exit 1 on disagreement",
        description="Print the paper's numbers beside jaxvib's, section by section. Exits "
        "non-zero when a reproduced number disagrees beyond its stated tolerance.",
    )
    p.add_argument(
        "--section", action="append", help="run only this section (repeatable); default all"
    )
    p.set_defaults(func=_cmd_reproduce)
    p = sub.add_parser(
        "identify",
        help="identify M, C, K (or M^-1 K, M^-1 C, D1) from a measured record",
        description="Read a record (.npz with arrays t, x, v, a, f and optional B; .csv "
        "with columns t, x1..xn, v1..vn, a1..an, f1..fr, forces at other DOFs as f1@DOF; "
        "universal file .uff/.unv dataset 58; MATLAB .mat; HDF5 .h5; strong motion .v2/.zip), "
        "identify it and print the matrices, eigenvalues and diagnostics. Exit 2 on a bad "
        "file, 1 when the data do not identify the model.",
    )
    p.add_argument("file", help="record file (.npz, .csv, .uff, .unv, .mat, .h5, .v2, .zip)")
    p.add_argument("--method", required=True, choices=list(_methods()))
    p.add_argument(
        "--forced",
        metavar="FILE",
        help="the forced-response record (for --method free-forced: FILE is the free response)",
    )
    p.add_argument(
        "--symmetric", action="store_true", help="constrain M, C, K symmetric (configuration space)"
    )
    p.add_argument(
        "--noise-relative",
        type=float,
        metavar="REL",
        help="bias-compensated least squares: the data carry white noise of REL times each "
        "channel's RMS (e.g. 0.01) on the --noise-on quantities",
    )
    p.add_argument(
        "--noise-absolute",
        type=float,
        metavar="SIGMA",
        help="bias-compensated least squares with noise of standard deviation SIGMA",
    )
    p.add_argument(
        "--noise-estimate",
        action="store_true",
        help="bias-compensated least squares with one relative noise level estimated from "
        "the data (reported as noise_level)",
    )
    p.add_argument(
        "--noise-on",
        default="x,v,a",
        metavar="Q,...",
        help="the noisy quantities for the --noise-* flags (default x,v,a)",
    )
    p.add_argument("--json", metavar="OUT", help="also write the results as JSON to OUT")
    p.set_defaults(func=_cmd_identify)
    p = sub.add_parser(
        "modes",
        help="stabilisation diagram and mode table of an input-output record (subspace)",
        description="Identify a record with measured inputs f by Subspace over a range of "
        "orders, print the modes that are stable across orders, and optionally draw the "
        "stabilisation diagram. Exit 2 on a bad file or options.",
    )
    p.add_argument("file", help="record file (.npz or .csv) with inputs f")
    p.add_argument("--orders", nargs=2, type=int, default=(2, 40), metavar=("LOW", "HIGH"))
    p.add_argument("--horizon", type=int, default=None, help="Hankel block rows")
    p.add_argument("--plot", metavar="PNG", help="write the stabilisation diagram here")
    p.add_argument("--json", metavar="OUT", help="also write the mode table as JSON to OUT")
    p.set_defaults(func=_cmd_modes)
    from ._study_cli import add_parser as _add_study

    _add_study(sub)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
