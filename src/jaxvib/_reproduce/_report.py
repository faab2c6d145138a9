"""Comparison rows for `jaxvib reproduce`: a computed number beside the paper's."""

import dataclasses
import math


@dataclasses.dataclass(frozen=True)
class Check:
    """One reproduced number.

    `tol` is absolute (`kind="abs"`, e.g. half a unit of the last printed digit) or
    relative (`kind="rel"`). `printed=None` marks a number the paper does not print
    (reported, with `tol` checked against `reference` when given).
    """

    label: str
    computed: float
    printed: float | None
    tol: float
    kind: str = "abs"
    reference: float | None = None

    @property
    def target(self) -> float | None:
        return self.printed if self.printed is not None else self.reference

    @property
    def error(self) -> float:
        if self.target is None:
            return 0.0
        d = abs(self.computed - self.target)
        if self.kind == "rel":
            return d / max(abs(self.target), 1e-300)
        return d

    @property
    def ok(self) -> bool:
        if self.target is None:
            return True
        return bool(math.isfinite(self.computed)) and self.error <= self.tol


@dataclasses.dataclass
class Report:
    """A section's output: text lines (tables, notes) and the checks that decide the exit
    code of `jaxvib reproduce`."""

    title: str
    lines: list[str] = dataclasses.field(default_factory=list)
    checks: list[Check] = dataclasses.field(default_factory=list)

    def add(self, check: Check) -> Check:
        self.checks.append(check)
        return check

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    def render(self) -> str:
        out = [self.title, "=" * len(self.title), *self.lines]
        bad = [c for c in self.checks if not c.ok]
        out.append(f"-> {len(self.checks) - len(bad)}/{len(self.checks)} checks within tolerance")
        for c in bad:
            out.append(
                f"   MISMATCH {c.label}: computed {c.computed:.6g}, paper {c.target}, "
                f"error {c.error:.3g} > tol {c.tol:.3g} ({c.kind})"
            )
        return "\n".join(out)
