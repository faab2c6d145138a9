"""Units of measured quantities: what a file says, converted to SI on reading.

jaxvib computes in SI (m, m/s, m/s^2, N, s). Readers convert every quantity whose file
states a unit, and record both the SI unit and the unit the file gave in
[`jaxvib.RecordInfo`][].
"""

import re

import numpy as np

SI = {"t": "s", "x": "m", "v": "m/s", "a": "m/s^2", "f": "N"}
_KIND = {"t": "time", "x": "length", "v": "velocity", "a": "acceleration", "f": "force"}
STANDARD_GRAVITY = 9.80665  # m/s^2 (the "g" of accelerometers and strong-motion files)

_LENGTH = {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "um": 1e-6, "in": 0.0254, "ft": 0.3048}
_TIME = {"s": 1.0, "sec": 1.0, "ms": 1e-3}
_FORCE = {"n": 1.0, "kn": 1e3, "mn": 1e-3, "lbf": 4.4482216152605, "lb": 4.4482216152605}


def _table() -> dict[str, dict[str, float]]:
    acc = {"g": STANDARD_GRAVITY, "gal": 1e-2, "mg": 1e-3 * STANDARD_GRAVITY}
    vel = {}
    for lu, lf in _LENGTH.items():
        for s in ("s", "sec"):
            vel[f"{lu}/{s}"] = lf
            for sq in (f"{s}^2", f"{s}2", f"{s}**2", f"{s}/{s}"):
                acc[f"{lu}/{sq}"] = lf
    return {
        "time": dict(_TIME),
        "length": dict(_LENGTH),
        "velocity": vel,
        "acceleration": acc,
        "force": dict(_FORCE),
    }


_FACTORS = _table()


def normalise(unit: str) -> str:
    """A unit label as the tables spell it: lower case, no spaces, `²` as `^2`."""
    return unit.strip().lower().replace(" ", "").replace("²", "^2")


def kind_of(unit: str) -> str | None:
    """`"length"`, `"velocity"`, `"acceleration"`, `"force"` or `"time"`; None if unknown."""
    u = normalise(unit)
    for kind, table in _FACTORS.items():
        if u in table:
            return kind
    return None


def factor(unit: str, quantity: str) -> float:
    """The factor that converts values of `quantity` ("t", "x", "v", "a", "f") given in
    `unit` to SI. Raises ValueError naming the unit and the units that would do."""
    kind = _KIND[quantity]
    table = _FACTORS[kind]
    u = normalise(unit)
    if u not in table:
        other = kind_of(unit)
        why = f"a {other} unit" if other else "not a unit jaxvib knows"
        known = ", ".join(sorted(k for k in table if not re.search(r"\*\*|sec|s2$|/s/s$", k)))
        raise ValueError(f"unit {unit!r} is {why}; `{quantity}` ({kind}) needs one of {known}.")
    return table[u]


def to_si(values, unit: str | None, quantity: str) -> np.ndarray:
    """`values` converted from `unit` to SI (`unit` None or empty: already SI)."""
    arr = np.asarray(values, dtype=float)
    if not unit:
        return arr
    f = factor(unit, quantity)
    return arr if f == 1.0 else arr * f
