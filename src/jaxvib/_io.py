"""Reading and writing measured time records (`.npz` and `.csv` here; UFF, MATLAB, HDF5
and strong-motion formats in `_formats/`, dispatched by extension)."""

import csv
import io
import os
import re
import zipfile
import zlib

import numpy as np

from ._record import RecordInfo, TimeRecord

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


def _real(path, name, val) -> np.ndarray:
    """`val` as a float64 array, or a RecordFileError naming the field (complex, text or
    object data are refused rather than silently cast)."""
    arr = np.asarray(val)
    if np.issubdtype(arr.dtype, np.complexfloating):
        _fail(
            path,
            f"`{name}` is complex (dtype {arr.dtype}); records hold real measured signals. "
            "Save the real part (or the magnitude) instead.",
        )
    if arr.dtype == np.bool_ or not (
        np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)
    ):
        _fail(path, f"`{name}` must hold real numbers, got dtype {arr.dtype}.")
    return arr.astype(np.float64)


def _build(path, fields: dict, require, info: RecordInfo | None = None) -> TimeRecord:
    missing = [q for q in ("t", *require) if fields.get(q) is None]
    if missing:
        _fail(path, f"missing field(s) {', '.join(missing)} (need t, {', '.join(require)}).")
    fields = {k: (None if v is None else _real(path, k, v)) for k, v in fields.items()}
    t = fields["t"]
    if t.ndim != 1:
        _fail(path, f"`t` must be one-dimensional, got shape {t.shape}.")
    for q in (*_QUANTITIES, "t"):
        val = fields.get(q)
        if val is None:
            continue
        arr = val
        if arr.ndim not in (1, 2) and q != "t":
            _fail(path, f"`{q}` must be a (samples, channels) array, got shape {arr.shape}.")
        if arr.shape[:1] != t.shape:
            _fail(
                path,
                f"`{q}` has {arr.shape[0] if arr.ndim else 0} samples but `t` has "
                f"{t.shape[0]}: every quantity needs one row per time.",
            )
        bad = np.argwhere(~np.isfinite(arr))
        if bad.size:
            _fail(path, f"`{q}` contains NaN or inf (first at sample {int(bad[0][0]) + 1}).")
    if t.shape[0] < 2:
        _fail(path, f"`t` holds {t.shape[0]} sample(s); a record needs at least 2.")
    if fields.get("B") is not None and not np.all(np.isfinite(fields["B"])):
        _fail(path, "`B` contains NaN or inf.")
    d = np.diff(t)
    if np.any(d <= 0):
        j = int(np.flatnonzero(d <= 0)[0])
        _fail(
            path,
            f"times are not strictly increasing (t[{j + 1}] = {t[j + 1]!r} after "
            f"t[{j}] = {t[j]!r}).",
        )
    try:
        return TimeRecord(**{k: fields.get(k) for k in ("t", *_QUANTITIES, "B")}, info=info)
    except (ValueError, TypeError) as e:
        _fail(path, str(e))


# Everything numpy's and zipfile's readers raise on a damaged, truncated or foreign file.
# (RuntimeError: a flag bit says "encrypted"; NotImplementedError: an unknown compression
# method; MemoryError: a damaged header that asks for a huge array; all found by fuzzing.)
_NPZ_ERRORS = (
    OSError,
    ValueError,
    EOFError,
    KeyError,
    RuntimeError,
    NotImplementedError,
    MemoryError,
    zipfile.BadZipFile,
    zlib.error,
)


def _load_npz(path, require):
    if os.path.getsize(path) == 0:
        _fail(path, "empty file (0 bytes); expected an .npz archive with arrays t, x, v, a, f.")
    fields = {}
    # Our own file handle: numpy leaks the one it opens when the archive is damaged.
    with open(path, "rb") as fh:
        try:
            z = np.load(fh, allow_pickle=False)
        except _NPZ_ERRORS as e:
            _fail(path, f"cannot read as .npz ({type(e).__name__}: {e}); is it truncated?")
        if not isinstance(z, np.lib.npyio.NpzFile):
            _fail(path, "not an .npz archive (a single .npy array?); save with numpy.savez.")
        with z:
            for k in z.files:
                try:
                    fields[k] = np.asarray(z[k])
                except _NPZ_ERRORS as e:
                    _fail(
                        path,
                        f"array `{k}` cannot be read ({type(e).__name__}: {e}); the file is "
                        "truncated or damaged.",
                    )
    if "inputs" in fields or "outputs" in fields:
        return _input_output_layout(path, fields)
    unknown = sorted(set(fields) - {"t", "B", *_QUANTITIES})
    if unknown:
        _fail(
            path,
            f"unknown array(s) {', '.join(unknown)}; expected t, x, v, a, f, B (or t, "
            "inputs, outputs for a record of measured inputs and responses).",
        )
    return fields, None


_IO_KEYS = ("t", "inputs", "outputs", "input_channels", "output_channels")


def _input_output_layout(path, fields):
    """`inputs` (m, r) -> `f`, `outputs` (m, p) -> `a`, with the channel labels in the
    record's info (see `load_record`)."""
    for have, lack in (("inputs", "outputs"), ("outputs", "inputs")):
        if have in fields and lack not in fields:
            _fail(
                path,
                f"has `{have}` but no `{lack}`: a record of measured inputs and responses "
                "needs both (m, channels) arrays.",
            )
    mixed = sorted(set(fields) & {"x", "v", "a", "f", "B"})
    if mixed:
        _fail(
            path,
            f"mixes `inputs`/`outputs` with {', '.join(mixed)}; use one layout: t, inputs, "
            "outputs (measured inputs and acceleration responses) or t, x, v, a, f, B.",
        )
    unknown = sorted(set(fields) - set(_IO_KEYS))
    if unknown:
        _fail(path, f"unknown array(s) {', '.join(unknown)}; expected {', '.join(_IO_KEYS)}.")
    if "t" not in fields:
        _fail(path, "missing field t (the sample times, s).")
    t = np.asarray(fields["t"])
    out = {"t": t}
    labels = {}
    for key, q in (("inputs", "f"), ("outputs", "a")):
        arr = _real(path, key, fields[key])
        if arr.ndim == 1:
            arr = arr[:, None]
        if arr.ndim != 2 or arr.shape[1] == 0:
            _fail(path, f"`{key}` must be a (samples, channels) array, got shape {arr.shape}.")
        if t.ndim == 1 and arr.shape[0] != t.shape[0]:
            _fail(
                path,
                f"`{key}` has {arr.shape[0]} samples but `t` has {t.shape[0]}: one row per "
                "time.",
            )
        bad = np.argwhere(~np.isfinite(arr))
        if bad.size:
            _fail(path, f"`{key}` contains NaN or inf (first at sample {int(bad[0][0]) + 1}).")
        out[q] = arr
        name = key[:-1] + "_channels"
        if name in fields:
            ch = np.asarray(fields[name]).ravel()
            if ch.shape[0] != arr.shape[1]:
                _fail(
                    path,
                    f"`{name}` has {ch.shape[0]} label(s) but `{key}` has {arr.shape[1]} "
                    "channel(s).",
                )
            labels[q] = tuple(f"chan {c}" for c in ch.tolist())
        else:
            labels[q] = tuple(f"{key} {j + 1}" for j in range(arr.shape[1]))
    # TimeRecord needs a B (n x r) with inputs: a placeholder here (the inputs drive no DOF
    # as forces): the identity when r = p (TimeRecord's own default), zeros otherwise.
    r, p = out["f"].shape[1], out["a"].shape[1]
    out["B"] = np.eye(p) if r == p else np.zeros((p, r))
    none = "(none given; values kept as in the file)"
    info = RecordInfo(
        units=(("a", "as in the file"), ("f", "as in the file")),
        file_units=(("a", none), ("f", none)),
        dofs=labels["a"],
        forces=labels["f"],
        unmapped=(
            "`inputs` read as measured input channels in `f` (e.g. support accelerations: "
            "not forces; `B` is a placeholder), `outputs` as acceleration responses in `a`.",
        ),
        source=f"{os.fspath(path)} (.npz, inputs/outputs layout)",
    )
    return out, info


def _decode(path) -> str:
    try:
        with open(path, "rb") as fh:
            raw = fh.read()
    except OSError as e:
        _fail(path, f"cannot read ({type(e).__name__}: {e}).")
    try:
        return raw.decode("utf-8-sig")  # also strips a UTF-8 byte-order mark
    except UnicodeDecodeError:
        # Numbers are ASCII; only comments may carry other characters. Latin-1 decodes any
        # byte, so a comment written by a Windows tool (e.g. "°C") does not block the read.
        return raw.decode("latin-1")


def _load_csv(path, require):
    text = _decode(path)
    if "\0" in text:
        _fail(path, "contains NUL bytes: a binary file, not CSV text.")
    try:
        rows = [
            r
            for r in csv.reader(io.StringIO(text, newline=""))
            if r and not r[0].lstrip().startswith("#")
        ]
    except csv.Error as e:
        _fail(path, f"malformed CSV ({e}).")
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
    data = np.empty((len(body), len(header)))
    for i, r in enumerate(body):
        for j, c in enumerate(r):
            try:
                data[i, j] = float(c) if c.strip() else np.nan
            except ValueError:
                _fail(
                    path,
                    f"row {i + 2}, column {header[j]!r}: non-numeric value {c.strip()!r} "
                    "(complex numbers and text are not allowed).",
                )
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


_DEFAULT_REQUIRE = ("x", "v", "a", "f")


def load_record(path, *, require=_DEFAULT_REQUIRE) -> TimeRecord:
    r"""Read a measured [`jaxvib.TimeRecord`][] from a file, chosen by its extension.

    - `.npz`: arrays `t` (m,), `x`, `v`, `a` (m, n), `f` (m, r) and optional `B` (n, r).
      Or the layout of measured inputs and responses (strong-motion records, e.g. the
      Painter Street Overpass file in shared/data): `t`, `inputs` (m, r), `outputs`
      (m, p), optional `input_channels` (r,) and `output_channels` (p,) labels. The inputs
      are read into `f` as measured input channels, the outputs into `a` as acceleration
      responses (p channels), and the default `require` becomes `("a", "f")`. On an
      earthquake record the inputs are support (base) accelerations, not forces: `B` is
      only a placeholder (the identity when r = p, zeros otherwise; `TimeRecord` needs
      one), and an identifier that accepts any measured input (`Subspace`)
      then gives the model from the measured support motion to the response (the modes
      of the structure with its supports moving as measured, relative to that excitation);
      identifiers that need force locations do not apply. No units are converted (the
      layout states none; `record.info` says so and holds the channel labels).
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
    fields (or `inputs` without `outputs`, or the two layouts mixed), NaN or inf, complex or text data, unequal lengths, non-increasing times, and
    damaged files (truncated or empty archives, directories, binary data). CSV text may
    start with a UTF-8 byte-order mark; comments may be UTF-8 or Latin-1.
    """
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if not os.path.exists(path):
        _fail(path, "no such file.")
    if os.path.isdir(path):
        _fail(path, "is a directory, not a record file.")
    info = None
    if ext == ".npz":
        fields, info = _load_npz(path, require)
        if info is not None and tuple(require) == _DEFAULT_REQUIRE:
            require = ("a", "f")  # the inputs/outputs layout has exactly these
    elif ext == ".csv":
        fields = _load_csv(path, require)
    else:
        from . import _formats

        rec = _formats.read(path, ext, require, _build)
        if rec is None:
            _fail(path, f"unknown extension {ext!r}; use one of {', '.join(_EXTENSIONS)}.")
        return rec
    return _build(path, fields, require, info)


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
