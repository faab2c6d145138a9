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
    from ._study_cli import add_parser as _add_study

    _add_study(sub)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
