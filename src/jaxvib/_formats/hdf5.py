"""HDF5 through h5py: long records (datasets read straight into arrays, written chunked)
and study results.

Layout: datasets `t`, `x`, `v`, `a`, `f`, `B` at the root, each with an attribute `units`;
root attributes `dofs` and `forces` (label lists). MATLAB v7.3 `.mat` files use the same
reader with MATLAB's column-major transposition undone.
"""

import os

import numpy as np

from ._common import fail, need
from .mat import finish

_ARRAYS = ("t", "x", "v", "a", "f", "B")


def _h5py():
    return need("h5py", "Reading or writing HDF5 files (.h5, .hdf5)")


def _text(val) -> str:
    if isinstance(val, bytes):
        return val.decode("utf-8", "replace")
    if isinstance(val, np.ndarray):  # MATLAB v7.3 char arrays: uint16 codes
        return "".join(chr(int(c)) for c in val.ravel())
    return str(val)


def read_record(path, *, matlab: bool = False):
    h5py = _h5py()
    noun = "variable" if matlab else "dataset"
    try:
        fh = h5py.File(os.fspath(path), "r")
    except Exception as e:  # OSError for non-HDF5 or truncated files
        fail(path, f"cannot read as HDF5 ({type(e).__name__}: {e}).")
    fields, units, unmapped = {}, {}, []
    with fh:
        for k in fh:
            obj = fh[k]
            if k.startswith("#"):  # MATLAB v7.3 housekeeping (#refs#, #subsystem#)
                continue
            if k in _ARRAYS:
                if not isinstance(obj, h5py.Dataset):
                    fail(path, f"{noun} `{k}` is a group, not an array.")
                arr = obj[()]
                if arr.dtype.kind not in "fiu":
                    fail(path, f"{noun} `{k}` must hold real numbers, got dtype {arr.dtype}.")
                fields[k] = arr.T if matlab else arr
                if "units" in obj.attrs:
                    units[k] = _text(obj.attrs["units"])
            elif matlab and k == "units" and isinstance(obj, h5py.Group):
                units.update({q: _text(obj[q][()]) for q in obj})
            elif k in ("dofs", "forces", "units"):
                if matlab:  # cell arrays are object references in v7.3 files
                    unmapped.append(
                        f"variable `{k}` (a MATLAB v7.3 {type(obj).__name__.lower()}) is not "
                        "read; save with -v7 to keep labels and units."
                    )
                continue
            else:
                unmapped.append(f"{noun} `{k}` is not one of t, x, v, a, f, B; skipped.")
        labels = {
            name: [_text(s) for s in np.atleast_1d(fh.attrs[name])] if name in fh.attrs else []
            for name in ("dofs", "forces")
        }
    return finish(
        path,
        noun,
        fields,
        units,
        labels["dofs"],
        labels["forces"],
        unmapped,
        f"{os.fspath(path)} ({'MATLAB v7.3' if matlab else 'HDF5'})",
    )


def write_record(path, record):
    h5py = _h5py()
    from .._units import SI

    with h5py.File(os.fspath(path), "w") as fh:
        fh.attrs["format"] = "jaxvib TimeRecord"
        for q in _ARRAYS:
            val = getattr(record, q)
            if val is None or (q == "B" and record.f is None):
                continue
            arr = np.asarray(val)
            ds = fh.create_dataset(q, data=arr, chunks=True if arr.size > 65536 else None)
            if q in SI:
                ds.attrs["units"] = SI[q]
        info = record.info
        if info is not None and len(info.dofs) == record.n:
            fh.attrs["dofs"] = list(info.dofs)
        if info is not None and record.f is not None and len(info.forces) == record.f.shape[1]:
            fh.attrs["forces"] = list(info.forces)


def write_tree(path, tree, *, meta=None):
    """Any pytree of arrays (a study result, an Identification) as one dataset per leaf,
    named by its key path; `meta` strings as root attributes."""
    import jax

    h5py = _h5py()
    leaves = jax.tree_util.tree_leaves_with_path(tree)
    with h5py.File(os.fspath(path), "w") as fh:
        fh.attrs["format"] = f"jaxvib {type(tree).__name__}"
        for k, v in (meta or {}).items():
            fh.attrs[k] = str(v)
        for kp, leaf in leaves:
            name = jax.tree_util.keystr(kp).strip(".").replace("[", "/").replace("]", "")
            name = name.replace("'", "").replace('"', "").replace(".", "/") or "value"
            fh.create_dataset(name, data=np.asarray(leaf))


def read_tree(path, like):
    """The pytree `like` (same structure) with leaves read from `write_tree`'s file."""
    import jax

    h5py = _h5py()
    leaves, treedef = jax.tree_util.tree_flatten_with_path(like)
    out = []
    try:
        fh = h5py.File(os.fspath(path), "r")
    except Exception as e:
        fail(path, f"cannot read as HDF5 ({type(e).__name__}: {e}).")
    with fh:
        for kp, leaf in leaves:
            name = jax.tree_util.keystr(kp).strip(".").replace("[", "/").replace("]", "")
            name = name.replace("'", "").replace('"', "").replace(".", "/") or "value"
            if name not in fh:
                fail(
                    path,
                    f"dataset `{name}` is missing; was the file written for a "
                    f"{type(like).__name__} of this shape?",
                )
            arr = fh[name][()]
            want = tuple(getattr(leaf, "shape", np.shape(leaf)))
            if arr.shape != want:
                fail(path, f"dataset `{name}`: shape {arr.shape}, expected {want}.")
            out.append(arr)
    return jax.tree_util.tree_unflatten(treedef, out)
