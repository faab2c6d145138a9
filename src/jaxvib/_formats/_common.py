"""Shared pieces of the file readers: failing with a message that names file, dataset and
field; optional imports with the extra that brings them; SI conversion with bookkeeping."""

import importlib
import os

import numpy as np

from .. import _units
from .._io import RecordFileError

# Which optional extra installs each library (pyproject.toml).
_EXTRA = {
    "pyuff": "uff",
    "scipy": "mat",
    "h5py": "hdf5",
    "quakeio": "strong-motion",
    "control": "control",
}


def fail(path, msg):
    raise RecordFileError(f"{os.fspath(path)}: {msg}")


def need(module: str, what: str):
    """Import an optional library, or an ImportError that says which extra installs it."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        extra = _EXTRA.get(module.split(".")[0], module)
        raise ImportError(
            f"{what} needs the optional package `{module.split('.')[0]}`: "
            f"pip install 'jaxvib[{extra}]'."
        ) from e


def blank(label) -> bool:
    return label is None or str(label).strip().upper() in ("", "NONE")


class Units:
    """Collects, per quantity, the SI unit and what the file said (for `RecordInfo`)."""

    def __init__(self):
        self.file: dict[str, list[str]] = {}

    def convert(self, path, where: str, field: str, values, unit, q: str) -> np.ndarray:
        unit = None if blank(unit) else str(unit).strip()
        try:
            out = _units.to_si(values, unit, q)
        except ValueError as e:
            fail(path, f"{where}: field `{field}`: {e}")
        said = "(none given; taken as SI)" if unit is None else unit
        lst = self.file.setdefault(q, [])
        if said not in lst:
            lst.append(said)
        return out

    def info(self, present) -> tuple[dict, dict]:
        si = {q: _units.SI[q] for q in present}
        given = {}
        for q, said in self.file.items():
            if q in present and [_units.normalise(s) for s in said] != [_units.normalise(si[q])]:
                given[q] = ", ".join(said)
        return si, given
