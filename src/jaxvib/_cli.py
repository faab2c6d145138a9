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
    return int(v) if k == "rank" or np.issubdtype(v.dtype, np.integer) else float(v)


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
    return cls(**options)


def _cmd_identify(args) -> int:
    import json

    import numpy as np

    from . import IdentificationError, identify, load_record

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
            "units": None if records[0].info is None else dict(records[0].info.units),
            "dofs": None if records[0].info is None else list(records[0].info.dofs),
        }
        if args.forced:
            out["forced"] = str(args.forced)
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
    p.add_argument("--json", metavar="OUT", help="also write the results as JSON to OUT")
    p.set_defaults(func=_cmd_identify)
    from ._study_cli import add_parser as _add_study

    _add_study(sub)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
