"""File formats beyond `.npz`/`.csv`: one small reader/writer per format, each through a
well-kept library installed by an optional extra (pyuff, scipy.io, h5py, quakeio).

`jaxvib.load_record` / `jaxvib.save_record` dispatch here by extension.
"""

import json
import os

import equinox as eqx
import numpy as np

from .._io import RecordFileError
from .._record import RecordInfo, TimeRecord
from . import hdf5, mat, strong_motion, uff
from ._common import fail

_READERS = {
    ".uff": uff.read_record,
    ".unv": uff.read_record,
    ".mat": mat.read_record,
    ".h5": hdf5.read_record,
    ".hdf5": hdf5.read_record,
    **{ext: strong_motion.read_record for ext in strong_motion.EXTENSIONS},
}
_WRITERS = {
    ".uff": uff.write_record,
    ".unv": uff.write_record,
    ".mat": mat.write_record,
    ".h5": hdf5.write_record,
    ".hdf5": hdf5.write_record,
}
READ_EXTENSIONS = tuple(_READERS)
WRITE_EXTENSIONS = tuple(_WRITERS)


def read(path, ext: str, require, build) -> TimeRecord | None:
    """The record in `path` (None: not a format handled here). `build` is `_io._build`,
    which checks lengths, finiteness and times and names the field."""
    reader = _READERS.get(ext)
    if reader is None:
        return None
    fields, info = reader(path)
    rec = build(path, {k: v for k, v in fields.items() if v is not None}, require)
    return TimeRecord(t=rec.t, x=rec.x, v=rec.v, a=rec.a, f=rec.f, B=rec.B, info=RecordInfo(**info))


def write(path, ext: str, record: TimeRecord) -> bool:
    writer = _WRITERS.get(ext)
    if writer is None:
        return False
    writer(path, record)
    return True


class FrequencyResponse(eqx.Module):
    r"""Measured or computed frequency response functions $H_{ij}(\omega)$.

    **Fields:**

    - `omega`: (K,) frequencies (rad/s), increasing.
    - `H`: (K, p, r) complex FRF matrix: response DOF i over force channel j.
    - `kind`: `"receptance"` (m/N), `"mobility"` (m/s/N) or `"accelerance"` (m/s^2/N).
    - `info`: optional [`jaxvib.RecordInfo`][]: response DOF labels in `dofs`, reference
      (force) labels in `forces`.

    **Example:** `jv.FrequencyResponse(w, jv.frequency_response(model, w))` (receptance).
    """

    omega: np.ndarray
    H: np.ndarray
    kind: str = eqx.field(static=True)
    info: RecordInfo | None = eqx.field(static=True)

    def __init__(self, omega, H, kind: str = "receptance", info: RecordInfo | None = None):
        if kind not in ("receptance", "mobility", "accelerance"):
            raise ValueError(
                f"`kind` must be 'receptance', 'mobility' or 'accelerance', got {kind!r}."
            )
        omega = np.asarray(omega, dtype=float).ravel()
        H = np.asarray(H, dtype=complex)
        if H.ndim == 1:
            H = H[:, None, None]
        if H.ndim != 3 or H.shape[0] != omega.size:
            raise ValueError(
                f"`H` must be (K, p, r) with K = len(omega) = {omega.size}, got {H.shape}."
            )
        if omega.size and np.any(np.diff(omega) <= 0):
            raise ValueError("`omega` must be strictly increasing (rad/s).")
        self.omega, self.H, self.kind, self.info = omega, H, kind, info


def load_frf(path) -> FrequencyResponse:
    """Read FRFs (universal file dataset 58, function type 4) into a
    [`jaxvib.FrequencyResponse`][]: frequencies in rad/s, units converted to SI per N,
    responses and references labelled by node and direction.

    Raises `RecordFileError` naming the dataset and field of anything it cannot use.
    """
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if not os.path.isfile(path):
        fail(path, "no such file.")
    if ext not in (".uff", ".unv"):
        fail(path, f"FRFs are read from universal files (.uff, .unv), got {ext!r}.")
    omega, H, kind, info = uff.read_frf(path)
    return FrequencyResponse(omega, H, kind, RecordInfo(**info))


def save_frf(path, frf: FrequencyResponse) -> None:
    """Write a [`jaxvib.FrequencyResponse`][] as universal file dataset 58 FRFs (binary,
    double precision, frequencies in Hz)."""
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext not in (".uff", ".unv"):
        raise ValueError(f"`path` must end in .uff or .unv for FRFs, got {ext!r}.")
    uff.write_frf(path, frf)


def load_nodes(path) -> dict[int, np.ndarray]:
    """Node coordinates from universal file datasets 15 or 2411: `{node: array([x, y, z])}`."""
    if not os.path.isfile(path):
        fail(path, "no such file.")
    return uff.read_nodes(path)


def mode_table(model, dofs=None) -> list[dict]:
    r"""The complex modes of an identified or true model, one dict per underdamped mode
    (eigenvalue $\lambda$ with positive imaginary part, by ascending damped frequency):
    `number`, `eigenvalue` (complex, rad/s), `natural_frequency_hz` ($|\lambda|/2\pi$),
    `damping_ratio` ($-\mathrm{Re}\lambda/|\lambda|$), `shape` (complex, n, largest
    component 1) and `dofs` (labels)."""
    model = getattr(model, "model", model)  # an Identification
    A = np.asarray(model.state_space()[0])
    n = A.shape[0] // 2
    lam, V = np.linalg.eig(A)
    keep = np.flatnonzero(lam.imag > 0)
    keep = keep[np.argsort(lam.imag[keep])]
    labels = list(dofs) if dofs is not None else [f"{i + 1}+X" for i in range(n)]
    if len(labels) != n:
        raise ValueError(f"`dofs` has {len(labels)} labels for a model with {n} DOFs.")
    out = []
    for k, i in enumerate(keep):
        phi = V[:n, i]
        phi = phi / phi[np.argmax(np.abs(phi))]
        out.append(
            dict(
                number=k + 1,
                eigenvalue=complex(lam[i]),
                natural_frequency_hz=float(abs(lam[i]) / (2 * np.pi)),
                damping_ratio=float(-lam[i].real / abs(lam[i])),
                shape=phi,
                dofs=labels,
            )
        )
    return out


def save_modes(path, model, *, dofs=None, nodes=None) -> None:
    """Write the complex modes of `model` (a model or an `Identification`) as universal
    file dataset 55 (`.uff`/`.unv`; complex eigenvalue analysis, translations per node,
    with `nodes` `{node: (x, y, z)}` as dataset 2411) or as JSON (`.json`).

    `dofs`: labels "node+direction" per DOF (e.g. `("1+X", "2+X")`; default DOF i at node
    i+1, +X; `record.info.dofs` of a read record fits).
    """
    ext = os.path.splitext(os.fspath(path))[1].lower()
    modes = mode_table(model, dofs)
    labels = modes[0]["dofs"] if modes else list(dofs or [])
    if ext in (".uff", ".unv"):
        if any(uff.parse_dof(s) is None for s in labels):
            raise ValueError("`dofs` labels must read node+direction (e.g. '3+X') for UFF.")
        uff.write_modes(path, modes, labels, nodes)
    elif ext == ".json":
        doc = {
            "format": "jaxvib modes",
            "dofs": labels,
            "nodes": None
            if nodes is None
            else {str(k): list(map(float, v)) for k, v in nodes.items()},
            "modes": [
                {
                    **{k: v for k, v in m.items() if k not in ("shape", "dofs", "eigenvalue")},
                    "eigenvalue": {"real": m["eigenvalue"].real, "imag": m["eigenvalue"].imag},
                    "natural_frequency_rad_s": abs(m["eigenvalue"]),
                    "shape": {"real": m["shape"].real.tolist(), "imag": m["shape"].imag.tolist()},
                }
                for m in modes
            ],
        }
        with open(path, "w") as fh:
            json.dump(doc, fh, indent=2)
    else:
        raise ValueError(f"`path` must end in .uff, .unv or .json, got {ext!r}.")


def save_results(path, tree, *, meta=None) -> None:
    """Write any result pytree (a `MonteCarloResult`, an `Identification`, a sweep) to
    HDF5, one dataset per array leaf named by its path; read back with
    [`jaxvib.load_results`][]."""
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext not in (".h5", ".hdf5"):
        raise ValueError(f"`path` must end in .h5 or .hdf5, got {ext!r}.")
    hdf5.write_tree(path, tree, meta=meta)


def load_results(path, like):
    """Read what [`jaxvib.save_results`][] wrote into the structure of `like` (a result of
    the same shape, e.g. from `jax.eval_shape`)."""
    if not os.path.isfile(path):
        fail(path, "no such file.")
    return hdf5.read_tree(path, like)


__all__ = ["RecordFileError"]
