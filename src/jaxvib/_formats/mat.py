"""MATLAB `.mat` files through scipy.io (v4 to v7); v7.3 files are HDF5 and go to h5py.

Variables `t`, `x`, `v`, `a`, `f`, `B` as in `.npz`; a channel matrix stored one channel
per row (n x m, as MATLAB users often do) is transposed when its other side matches t.
Optional `units` (a struct of strings, e.g. `units.a = 'g'`), `dofs` and `forces` (cell
arrays of labels) are read and written too.
"""

import os

import numpy as np

from ._common import Units, fail, need

_ARRAYS = ("t", "x", "v", "a", "f", "B")
_META = ("units", "dofs", "forces")


def _strings(val) -> list[str]:
    arr = np.asarray(val, dtype=object).ravel()
    out = []
    for s in arr:
        s = np.asarray(s).ravel()
        out.append(str(s[0]) if s.size else "")
    return out


def _units_struct(path, val) -> dict:
    try:
        names = val.dtype.names
    except AttributeError:
        names = None
    if not names:
        fail(path, "variable `units` must be a struct of strings (units.a = 'g').")
    out = {}
    for k in names:
        s = _strings(val[k])
        out[k] = s[0] if s else ""
    return out


def orient(path, where, fields, units_given, m_hint=None):
    """Shared by .mat and HDF5: ravel t, turn (n, m) channel matrices into (m, n)."""
    if "t" not in fields:
        return fields
    t = np.asarray(fields["t"])
    if t.ndim == 2 and 1 in t.shape:
        t = t.ravel()
    fields["t"] = t
    m = t.shape[0] if t.ndim == 1 else None
    for q in ("x", "v", "a", "f"):
        if q in fields and m is not None:
            arr = np.asarray(fields[q])
            if arr.ndim == 1:
                arr = arr[:, None]
            if arr.ndim == 2 and arr.shape[0] != m and arr.shape[1] == m:
                arr = arr.T
            fields[q] = arr
    return fields


def read_record(path):
    sio = need("scipy.io", "Reading MATLAB .mat files")
    try:
        raw = sio.loadmat(os.fspath(path), squeeze_me=False, struct_as_record=True)
    except NotImplementedError:  # MATLAB v7.3: an HDF5 file
        from . import hdf5

        return hdf5.read_record(path, matlab=True)
    except Exception as e:  # scipy raises ValueError, TypeError, OSError on damaged files
        fail(path, f"cannot read as a MATLAB .mat file ({type(e).__name__}: {e}).")
    fields, meta, unmapped = {}, {}, []
    for k, val in raw.items():
        if k.startswith("__"):
            continue
        if k in _ARRAYS:
            arr = np.asarray(val)
            if arr.dtype.kind not in "fiu" and arr.dtype != bool:
                fail(
                    path,
                    f"variable `{k}` must be a numeric matrix, got MATLAB class "
                    f"{'struct/cell' if arr.dtype.kind in 'OV' else arr.dtype}.",
                )
            fields[k] = arr
        elif k in _META:
            meta[k] = val
        else:
            unmapped.append(
                f"variable `{k}` is not one of t, x, v, a, f, B, units, dofs, forces; skipped."
            )
    units_given = _units_struct(path, meta["units"]) if "units" in meta else {}
    return finish(
        path,
        "variable",
        fields,
        units_given,
        _strings(meta["dofs"]) if "dofs" in meta else [],
        _strings(meta["forces"]) if "forces" in meta else [],
        unmapped,
        f"{os.fspath(path)} (MATLAB .mat)",
    )


def finish(path, noun, fields, units_given, dofs, forces, unmapped, source):
    """Units to SI, labels checked against the channel counts; the RecordInfo arguments."""
    fields = orient(path, noun, fields, units_given)
    bad = sorted(set(units_given) - {"t", "x", "v", "a", "f"})
    if bad:
        fail(path, f"{noun} `units` names {', '.join(bad)}; give units for t, x, v, a, f.")
    units = Units()
    for q in ("t", "x", "v", "a", "f"):
        if q in fields:
            fields[q] = units.convert(path, f"{noun} `units`", q, fields[q], units_given.get(q), q)
    present = [q for q in ("x", "v", "a", "f") if q in fields]
    si, given = units.info(present)
    n = next(
        (
            np.shape(fields[q])[1]
            for q in ("x", "v", "a")
            if q in fields and np.ndim(fields[q]) == 2
        ),
        None,
    )
    if dofs and n is not None and len(dofs) != n:
        fail(path, f"{noun} `dofs` has {len(dofs)} labels for {n} response channels.")
    r = np.shape(fields["f"])[1] if "f" in fields and np.ndim(fields["f"]) == 2 else None
    if forces and r is not None and len(forces) != r:
        fail(path, f"{noun} `forces` has {len(forces)} labels for {r} force channels.")
    return fields, dict(
        units=si,
        file_units=given,
        dofs=tuple(dofs),
        forces=tuple(forces),
        unmapped=tuple(unmapped),
        source=source,
    )


def write_record(path, record):
    sio = need("scipy.io", "Writing MATLAB .mat files")
    from .._units import SI

    out = {"t": np.asarray(record.t)[:, None]}
    units = {"t": "s"}
    for q in ("x", "v", "a", "f"):
        val = getattr(record, q)
        if val is not None:
            out[q] = np.asarray(val)
            units[q] = SI[q]
    if record.f is not None:
        out["B"] = np.asarray(record.B)
    out["units"] = units
    info = record.info
    if info is not None and len(info.dofs) == record.n:
        out["dofs"] = np.array(list(info.dofs), dtype=object)
    if info is not None and record.f is not None and len(info.forces) == record.f.shape[1]:
        out["forces"] = np.array(list(info.forces), dtype=object)
    sio.savemat(os.fspath(path), out, do_compression=True, oned_as="column")
