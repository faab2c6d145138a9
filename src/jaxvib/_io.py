"""Reading and writing measured time records (`.npz` and `.csv` here; UFF, MATLAB, HDF5
and strong-motion formats in `_formats/`, dispatched by extension)."""

import csv
import os
import re

import numpy as np

from ._record import TimeRecord

_QUANTITIES = ("x", "v", "a", "f")
_FORCE_AT = re.compile(r"^f(\d+)@(\d+)$")
_CHANNEL = re.compile(r"^([xvaf])(\d+)$")


# Every extension load_record reads (the readers beyond .npz/.csv live in _formats/).
_EXTENSIONS = (
    ".npz",
    ".csv",
    ".uff",
    ".unv",
    ".mat",
    ".h5",
    ".hdf5",
    ".v2",
    ".zip",
)


class RecordFileError(ValueError):
    """A record file that cannot be read: the message names the file and the problem."""


def _fail(path, msg):
    raise RecordFileError(f"{os.fspath(path)}: {msg}")


def _build(path, fields: dict, require) -> TimeRecord:
    missing = [q for q in ("t", *require) if fields.get(q) is None]
    if missing:
        _fail(path, f"missing field(s) {', '.join(missing)} (need t, {', '.join(require)}).")
    t = np.asarray(fields["t"], dtype=float)
    if t.ndim != 1:
        _fail(path, f"`t` must be one-dimensional, got shape {t.shape}.")
    for q in (*_QUANTITIES, "t"):
        val = fields.get(q)
        if val is None:
            continue
        arr = np.asarray(val, dtype=float)
        if arr.shape[:1] != t.shape:
            _fail(
                path,
                f"`{q}` has {arr.shape[0] if arr.ndim else 0} samples but `t` has "
                f"{t.shape[0]}: every quantity needs one row per time.",
            )
        bad = np.argwhere(~np.isfinite(arr))
        if bad.size:
            _fail(path, f"`{q}` contains NaN or inf (first at sample {int(bad[0][0]) + 1}).")
    d = np.diff(t)
    if np.any(d <= 0):
        j = int(np.flatnonzero(d <= 0)[0])
        _fail(
            path,
            f"times are not strictly increasing (t[{j + 1}] = {t[j + 1]!r} after "
            f"t[{j}] = {t[j]!r}).",
        )
    try:
        return TimeRecord(**{k: fields.get(k) for k in ("t", *_QUANTITIES, "B")})
    except (ValueError, TypeError) as e:
        _fail(path, str(e))


def _load_npz(path, require):
    try:
        with np.load(path, allow_pickle=False) as z:
            fields = {k: np.asarray(z[k]) for k in z.files}
    except (OSError, ValueError) as e:
        _fail(path, f"cannot read as .npz ({e}).")
    unknown = sorted(set(fields) - {"t", "B", *_QUANTITIES})
    if unknown:
        _fail(path, f"unknown array(s) {', '.join(unknown)}; expected t, x, v, a, f, B.")
    return fields


def _load_csv(path, require):
    with open(path, newline="") as fh:
        rows = [r for r in csv.reader(fh) if r and not r[0].lstrip().startswith("#")]
    if not rows:
        _fail(path, "empty file; expected a header row t, x1..xn, v1..vn, a1..an, f1..fr.")
    header = [h.strip() for h in rows[0]]
    body = rows[1:]
    for i, r in enumerate(body):
        if len(r) != len(header):
            _fail(
                path,
                f"row {i + 2} has {len(r)} values but the header has {len(header)} "
                "columns (unequal lengths).",
            )
    try:
        data = np.array([[float(c) if c.strip() else np.nan for c in r] for r in body], float)
    except ValueError as e:
        _fail(path, f"non-numeric value ({e}).")
    data = data.reshape(len(body), len(header))
    cols = {}
    fields: dict = {}
    force_dofs = {}
    for j, h in enumerate(header):
        if h == "t":
            fields["t"] = data[:, j]
            continue
        m = _FORCE_AT.match(h)
        if m:
            cols[("f", int(m.group(1)))] = j
            force_dofs[int(m.group(1))] = int(m.group(2))
            continue
        m = _CHANNEL.match(h)
        if not m:
            _fail(
                path,
                f"unknown column {h!r}; use t, x1..xn, v1..vn, a1..an, f1..fr "
                "(or f1@DOF to name the DOF a force drives).",
            )
        cols[(m.group(1), int(m.group(2)))] = j
    n = None
    for q in _QUANTITIES:
        idx = sorted(k for (qq, k) in cols if qq == q)
        if not idx:
            continue
        if idx != list(range(1, len(idx) + 1)):
            _fail(
                path,
                f"columns {q}1..{q}{len(idx)} must be numbered from 1 without gaps, "
                f"got {', '.join(f'{q}{k}' for k in idx)}.",
            )
        fields[q] = data[:, [cols[(q, k)] for k in idx]]
        if q != "f":
            if n is not None and len(idx) != n:
                _fail(path, f"{q} has {len(idx)} columns but the other responses have {n}.")
            n = len(idx)
    if force_dofs:
        r = fields["f"].shape[1]
        if len(force_dofs) != r:
            _fail(path, "give every force column as f<j>@<dof>, or none of them.")
        if n is None:
            _fail(path, "no response columns x, v or a.")
        B = np.zeros((n, r))
        for j, dof in force_dofs.items():
            if not 1 <= dof <= n:
                _fail(path, f"force f{j}@{dof} drives DOF {dof}, outside 1..{n}.")
            B[dof - 1, j - 1] = 1.0
        fields["B"] = B
    return fields


def load_record(path, *, require=("x", "v", "a", "f")) -> TimeRecord:
    r"""Read a measured [`jaxvib.TimeRecord`][] from a file, chosen by its extension.

    - `.npz`: arrays `t` (m,), `x`, `v`, `a` (m, n), `f` (m, r) and optional `B` (n, r).
    - `.csv`: a header row, then one row per sample. Columns `t`, `x1..xn`, `v1..vn`,
      `a1..an` (1-based DOF numbers) and `f1..fr`; B is the identity (r = n), or name the
      driven DOF of each force as `f1@8, f2@3, ...` (unit forces, B = columns of I).
      Lines starting with `#` are comments.
    - `.uff`/`.unv` (extra `uff`, pyuff): universal file dataset 58 time records
      (function type 1); the quantity from the ordinate data type (8 displacement,
      11 velocity, 12 acceleration, 9/13 force) or, when that is 0/1, from the unit label;
      DOFs are the (node, direction) pairs of the responses in file order; each force
      drives the DOF at its node and direction. FRFs, nodes and other datasets are skipped
      and listed in `record.info.unmapped`.
    - `.mat` (extra `mat`, scipy.io; v7.3 via h5py): variables `t, x, v, a, f, B`, optional
      `units` struct and `dofs`/`forces` cell arrays.
    - `.h5`/`.hdf5` (extra `hdf5`, h5py): datasets `t, x, v, a, f, B` with a `units`
      attribute each; root attributes `dofs`, `forces`.
    - `.v2`/`.zip` (CSMIP Volume 2 channel files and event archives), extra
      `strong-motion` (quakeio): one DOF per channel, with x, v and a.

    Units the file states (m, mm, cm, in, m/s, m/s^2, g, gal, cm/s^2, N, kN, lbf, ...) are
    converted to SI on reading; `record.info` (a [`jaxvib.RecordInfo`][]) states the SI
    units, the units the file gave, the DOF and force labels and what could not be mapped.

    **Arguments:** `path`; `require`: quantities that must be present.

    Raises `RecordFileError` (a `ValueError`) naming the file and the problem: missing
    fields, NaN or inf, unequal lengths, non-increasing times.
    """
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if not os.path.exists(path):
        _fail(path, "no such file.")
    if ext == ".npz":
        fields = _load_npz(path, require)
    elif ext == ".csv":
        fields = _load_csv(path, require)
    else:
        from . import _formats

        rec = _formats.read(path, ext, require, _build)
        if rec is None:
            _fail(path, f"unknown extension {ext!r}; use one of {', '.join(_EXTENSIONS)}.")
        return rec
    return _build(path, fields, require)


def save_record(path, record: TimeRecord) -> None:
    """Write a [`jaxvib.TimeRecord`][] as `.npz` (every field), `.csv` (the columns that
    [`jaxvib.load_record`][] reads; B must be the identity or columns of it), `.uff`/`.unv`
    (dataset 58, binary float64; B of signed identity columns), `.mat` or `.h5`/`.hdf5`
    (with SI units and the labels of `record.info`)."""
    ext = os.path.splitext(os.fspath(path))[1].lower()
    present = {
        q: np.asarray(getattr(record, q)) for q in _QUANTITIES if getattr(record, q) is not None
    }
    if ext == ".npz":
        extra = {} if record.B is None else {"B": np.asarray(record.B)}
        np.savez(path, t=np.asarray(record.t), **present, **extra)
        return
    if ext != ".csv":
        from . import _formats

        if not _formats.write(path, ext, record):
            raise ValueError(
                f"`path` must end in .npz, .csv, {', '.join(_formats.WRITE_EXTENSIONS)}; got "
                f"{ext!r}."
            )
        return
    header, cols = ["t"], [np.asarray(record.t)[:, None]]
    for q, val in present.items():
        if q == "f":
            B = np.asarray(record.B)
            if B.shape[0] == B.shape[1] and np.array_equal(B, np.eye(B.shape[0])):
                header += [f"f{j + 1}" for j in range(B.shape[1])]
            else:
                unit = (np.sum(B != 0, axis=0) == 1) & (np.max(B, axis=0) == 1)
                if not np.all(unit):
                    raise ValueError(
                        "CSV records need unit forces at single DOFs (B made of columns of the "
                        "identity); save this record as .npz instead."
                    )
                header += [f"f{j + 1}@{int(np.argmax(B[:, j])) + 1}" for j in range(B.shape[1])]
        else:
            header += [f"{q}{j + 1}" for j in range(val.shape[1])]
        cols.append(val)
    data = np.hstack(cols)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows([[repr(float(v)) for v in row] for row in data])
