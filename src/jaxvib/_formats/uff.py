"""Universal files (UFF/UNV) through pyuff: dataset 58 time records and FRFs, 15/2411
nodes, 55 modes.

DOFs are (node, direction) pairs; a channel measured in a negative direction (-X) is
stored as the positive DOF (+X) with its sign flipped, so forces and responses at one
node agree. Units come from each dataset's unit label (record 9, field 6); a missing label
means SI, and a dataset-164 unit system is reported, not applied.
"""

import gc
import os
import warnings

import numpy as np

from .. import _units
from ._common import Units, blank, fail, need

_DIR = {0: "", 1: "X", 2: "Y", 3: "Z", 4: "RX", 5: "RY", 6: "RZ"}
_DIR_CODE = {v: k for k, v in _DIR.items() if v}
# UFF "specific data type" (record 8-11, field 1) of an ordinate -> jaxvib quantity.
_SPEC = {8: "x", 11: "v", 12: "a", 9: "f", 13: "f"}
_SPEC_OUT = {"x": 8, "v": 11, "a": 12, "f": 13}
_SPEC_NAME = {
    0: "unknown",
    1: "general",
    2: "stress",
    3: "strain",
    5: "temperature",
    6: "heat flux",
    8: "displacement",
    9: "reaction force",
    11: "velocity",
    12: "acceleration",
    13: "excitation force",
    15: "pressure",
    16: "mass",
    17: "time",
    18: "frequency",
    19: "rpm",
}
_FUNC = {
    0: "general",
    1: "time response",
    2: "auto spectrum",
    3: "cross spectrum",
    4: "frequency response function",
    5: "transmissibility",
    6: "coherence",
    7: "auto correlation",
    8: "cross correlation",
    9: "power spectral density",
    10: "energy spectral density",
    11: "probability density function",
    12: "spectrum",
    13: "cumulative frequency distribution",
    14: "peaks valley",
    15: "stress/cycles",
    16: "strain/cycles",
    17: "orbit",
    18: "mode indicator function",
    19: "force pattern",
    20: "partial power",
    21: "partial coherence",
    22: "eigenvalue",
    23: "eigenvector",
    24: "shock response spectrum",
    25: "finite impulse response filter",
    26: "multiple coherence",
    27: "order function",
}
_KIND_OF = {"x": "receptance", "v": "mobility", "a": "accelerance"}
_Q_OF_KIND = {v: k for k, v in _KIND_OF.items()}


def _pyuff():
    return need("pyuff", "Reading or writing universal files (.uff, .unv)")


def dof_label(node: int, d: int) -> str:
    return f"{node}" if d == 0 else f"{node}+{_DIR[abs(d)]}"


def parse_dof(label: str):
    """(node, direction code) from a label like "3+X", or None."""
    s = str(label).strip()
    for sep in ("+", "-"):
        if sep in s:
            node, _, d = s.partition(sep)
            if node.isdigit() and d.upper() in _DIR_CODE:
                code = _DIR_CODE[d.upper()]
                return int(node), code if sep == "+" else -code
    return (int(s), 0) if s.isdigit() else None


def read_sets(path):
    pyuff = _pyuff()
    try:
        uff = pyuff.UFF(os.fspath(path))
        sets = uff.read_sets() if len(uff.get_set_types()) else []
    except Exception as e:  # pyuff raises bare Exception on damaged files
        fail(path, f"cannot read as a universal file ({type(e).__name__}: {e}).")
    return [sets] if isinstance(sets, dict) else list(sets)


def _where(i, ds) -> str:
    name = ds.get("id1")
    tag = "" if blank(name) else f", {str(name).strip()!r}"
    return f"dataset {i + 1} (type {ds.get('type')}{tag})"


def _int(path, where, ds, field) -> int:
    try:
        return int(ds[field])
    except (KeyError, TypeError, ValueError):
        fail(path, f"{where}: field `{field}` is missing or not an integer.")


def _quantity(ds, spec_field, unit_field):
    from .._units import kind_of

    spec = ds.get(spec_field)
    q = _SPEC.get(spec)
    if q is None and spec in (0, 1, None) and not blank(ds.get(unit_field)):
        q = {"length": "x", "velocity": "v", "acceleration": "a", "force": "f"}.get(
            kind_of(str(ds[unit_field]))
        )
    return q, spec


def _abscissa(path, where, ds, want: str):
    x = np.asarray(ds.get("x", ()), dtype=float).ravel()
    n = len(np.atleast_1d(ds.get("data", ())))
    if x.size != n or n < 2:
        fail(path, f"{where}: field `x` (abscissa) has {x.size} values for {n} data values.")
    unit = ds.get("abscissa_axis_units_lab")
    spec = ds.get("abscissa_spec_data_type")
    if want == "t":
        if spec not in (0, 1, 17, None):
            fail(
                path,
                f"{where}: field `abscissa_spec_data_type` is {spec} "
                f"({_SPEC_NAME.get(spec, 'other')}), not 17 (time).",
            )
        return x, unit
    if spec not in (0, 1, 18, None):
        fail(
            path,
            f"{where}: field `abscissa_spec_data_type` is {spec} "
            f"({_SPEC_NAME.get(spec, 'other')}), not 18 (frequency).",
        )
    return x, unit


def read_record(path):
    """Dataset-58 time responses as record fields plus the RecordInfo arguments."""
    sets = read_sets(path)
    if not sets:
        fail(path, "no datasets; expected dataset 58 time records.")
    units = Units()
    unmapped, chans = [], []
    for i, ds in enumerate(sets):
        where, typ = _where(i, ds), ds.get("type")
        if typ == 164:
            unmapped.append(
                f"{where}: the unit system (dataset 164) is not applied; each dataset's unit "
                "label (ordinate_axis_units_lab) decides, and a missing label means SI."
            )
            continue
        if typ in (15, 2411, 151, 2412, 18, 2420):
            continue  # geometry, header, coordinate systems: not signals
        if typ != 58:
            unmapped.append(f"{where}: not a dataset 58 time record; skipped.")
            continue
        ft = ds.get("func_type")
        if ft != 1:
            unmapped.append(
                f"{where}: function type {ft} ({_FUNC.get(ft, 'other')}) is not a time "
                "response; skipped (read FRFs with jaxvib.load_frf)."
            )
            continue
        q, spec = _quantity(ds, "ordinate_spec_data_type", "ordinate_axis_units_lab")
        node, d = _int(path, where, ds, "rsp_node"), _int(path, where, ds, "rsp_dir")
        if q is None:
            unmapped.append(
                f"{where}: node {node} direction {d}: ordinate_spec_data_type {spec} "
                f"({_SPEC_NAME.get(spec, 'other')}) is not displacement (8), velocity (11), "
                "acceleration (12) or force (9, 13); skipped."
            )
            continue
        if abs(d) > 6:
            fail(path, f"{where}: field `rsp_dir` is {d}; UFF directions are -6..6.")
        data = np.asarray(ds.get("data", ()))
        if np.iscomplexobj(data):
            fail(path, f"{where}: field `data` is complex; a time record must be real.")
        t, tunit = _abscissa(path, where, ds, "t")
        t = units.convert(path, where, "abscissa_axis_units_lab", t, tunit, "t")
        vals = units.convert(
            path, where, "ordinate_axis_units_lab", data, ds.get("ordinate_axis_units_lab"), q
        )
        sign = -1.0 if d < 0 else 1.0
        chans.append((i, where, q, (node, abs(d)), sign * vals, t))
    if not chans:
        fail(
            path,
            "no dataset 58 time records of displacement, velocity, acceleration or "
            "force (function type 1)." + (" " + " ".join(unmapped) if unmapped else ""),
        )
    i0, w0, _, _, _, t = chans[0]
    for _, where, _, _, _, tj in chans[1:]:
        if tj.shape != t.shape:
            fail(
                path,
                f"{where}: field `num_pts` is {tj.size} but {w0} has {t.size}; all time "
                "records of one test must have the same samples.",
            )
        if not np.allclose(tj, t, rtol=1e-9, atol=1e-12 * max(1.0, abs(t[-1]))):
            fail(
                path,
                f"{where}: fields `abscissa_min`/`abscissa_inc` give other sample "
                f"times than {w0}; all time records of one test must share the sampling.",
            )
    dofs, seen = [], {}
    for _, _w, q, key, _, _ in chans:
        if q != "f" and key not in dofs:
            dofs.append(key)
    fields = {"t": t}
    for q in ("x", "v", "a"):
        mine = [c for c in chans if c[2] == q]
        if not mine:
            continue
        cols = {}
        for _, where, _, key, vals, _ in mine:
            if key in cols:
                fail(
                    path,
                    f"{where}: fields `rsp_node`/`rsp_dir`: a second {q} record at DOF "
                    f"{dof_label(*key)} (first in {seen[(q, key)]}).",
                )
            cols[key], seen[(q, key)] = vals, where
        missing = [dof_label(*k) for k in dofs if k not in cols]
        if missing:
            fail(
                path,
                f"{mine[0][1]}: {q} is recorded at DOFs "
                f"{', '.join(dof_label(*k) for k in cols)} but not at {', '.join(missing)}; "
                "x, v and a of one record must be measured at the same DOFs (drop the "
                "extra datasets or add the missing ones).",
            )
        fields[q] = np.stack([cols[k] for k in dofs], axis=1)
    forces = [c for c in chans if c[2] == "f"]
    if forces:
        B = np.zeros((len(dofs), len(forces)))
        for j, (_, where, _, key, _, _) in enumerate(forces):
            if key not in dofs:
                fail(
                    path,
                    f"{where}: fields `rsp_node`/`rsp_dir`: the force acts at DOF "
                    f"{dof_label(*key)}, where no response is recorded (responses at "
                    f"{', '.join(dof_label(*k) for k in dofs) or 'none'}); B cannot be built.",
                )
            B[dofs.index(key), j] = 1.0
        fields["f"] = np.stack([c[4] for c in forces], axis=1)
        fields["B"] = B
    present = [q for q in ("x", "v", "a", "f") if q in fields]
    si, given = units.info(present)
    info = dict(
        units=si,
        file_units=given,
        dofs=tuple(dof_label(*k) for k in dofs),
        forces=tuple(dof_label(*c[3]) for c in forces),
        unmapped=tuple(unmapped),
        source=f"{os.fspath(path)} (universal file, dataset 58)",
    )
    return fields, info


def _dof_keys(record_info, n):
    labels = () if record_info is None else record_info.dofs
    keys = [parse_dof(s) for s in labels] if len(labels) == n else []
    if not keys or any(k is None for k in keys) or len(set(keys)) != n:
        return [(i + 1, 1) for i in range(n)]  # DOF i at node i+1, +X
    return keys


def _write(path, sets):
    pyuff = _pyuff()
    if os.path.exists(path):
        os.remove(path)
    try:
        # pyuff's binary writer reopens the file without closing it; the handles are
        # flushed and closed when dropped, so their ResourceWarnings are noise here.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ResourceWarning)
            pyuff.UFF(os.fspath(path)).write_sets(sets, "add")
            gc.collect()
    except Exception as e:  # pyuff raises bare Exception
        raise OSError(f"{os.fspath(path)}: pyuff could not write the file ({e}).") from e


def _even(t) -> bool:
    """Whether pyuff's even-abscissa header (written as %13.5e) reproduces t."""
    t0, dt = float(f"{t[0]:13.5e}"), float(f"{(t[1] - t[0]):13.5e}")
    rebuilt = t0 + dt * np.arange(t.size)
    return bool(np.allclose(rebuilt, t, rtol=0, atol=1e-12 * max(1.0, abs(t[-1]))))


def write_record(path, record):
    pyuff = _pyuff()
    t = np.asarray(record.t)
    even = _even(t)
    keys = _dof_keys(record.info, record.n)
    common = dict(
        binary=1,
        func_type=1,
        ref_node=0,
        ref_dir=0,
        x=t,
        abscissa_spacing=1 if even else 0,
        abscissa_spec_data_type=17,
        abscissa_axis_units_lab="s",
        orddenom_spec_data_type=0,
    )
    from .._units import SI

    sets = []
    for q in ("x", "v", "a"):
        val = getattr(record, q)
        if val is None:
            continue
        val = np.asarray(val)
        for j, (node, d) in enumerate(keys):
            sets.append(
                pyuff.prepare_58(
                    **common,
                    rsp_node=node,
                    rsp_dir=d,
                    data=val[:, j],
                    id1=f"{q}{j + 1} at {dof_label(node, d)}",
                    ordinate_spec_data_type=_SPEC_OUT[q],
                    ordinate_axis_units_lab=SI[q],
                )
            )
    if record.f is not None:
        B, f = np.asarray(record.B), np.asarray(record.f)
        for j in range(B.shape[1]):
            col = B[:, j]
            k = int(np.argmax(np.abs(col)))
            if np.count_nonzero(col) != 1 or abs(col[k]) != 1.0:
                raise ValueError(
                    "A universal file stores each force at one node and direction: B must be "
                    f"made of (signed) columns of the identity; column {j + 1} is {col.tolist()}."
                )
            node, d = keys[k]
            sets.append(
                pyuff.prepare_58(
                    **common,
                    rsp_node=node,
                    rsp_dir=d,
                    data=col[k] * f[:, j],
                    id1=f"f{j + 1} at {dof_label(node, d)}",
                    ordinate_spec_data_type=13,
                    ordinate_axis_units_lab="N",
                )
            )
    _write(path, sets)


# --- FRFs ------------------------------------------------------------------------------


def read_frf(path):
    """Dataset-58 FRFs (function type 4): omega (rad/s), H (K, p, r), kind, info args."""
    sets = read_sets(path)
    units_num, unmapped, chans = Units(), [], []
    for i, ds in enumerate(sets):
        where = _where(i, ds)
        if ds.get("type") != 58 or ds.get("func_type") != 4:
            if ds.get("type") == 58:
                unmapped.append(
                    f"{where}: function type {ds.get('func_type')} "
                    f"({_FUNC.get(ds.get('func_type'), 'other')}) is not an FRF; skipped."
                )
            continue
        q, spec = _quantity(ds, "ordinate_spec_data_type", "ordinate_axis_units_lab")
        if q not in ("x", "v", "a"):
            fail(
                path,
                f"{where}: field `ordinate_spec_data_type` is {spec} "
                f"({_SPEC_NAME.get(spec, 'other')}); an FRF needs displacement (8), velocity "
                "(11) or acceleration (12) over force.",
            )
        den = ds.get("orddenom_spec_data_type")
        if den not in (0, 9, 13, None):
            fail(
                path,
                f"{where}: field `orddenom_spec_data_type` is {den} "
                f"({_SPEC_NAME.get(den, 'other')}), not a force (9, 13).",
            )
        x, xunit = _abscissa(path, where, ds, "w")
        xu = "hz" if blank(xunit) else str(xunit).strip().lower().replace(" ", "")
        if xu not in ("hz", "rad/s"):
            fail(path, f"{where}: field `abscissa_axis_units_lab` is {xunit!r}; use Hz or rad/s.")
        omega = 2 * np.pi * x if xu == "hz" else x
        num = ds.get("ordinate_axis_units_lab")
        if not blank(num) and "/" in str(num) and blank(ds.get("orddenom_axis_units_lab")):
            head, _, tail = str(num).rpartition("/")  # "m/s^2/N": numerator over force
            from .._units import kind_of

            if kind_of(tail) == "force":
                num, den_unit = head, tail
            else:
                den_unit = None
        else:
            den_unit = ds.get("orddenom_axis_units_lab")
        H = units_num.convert(
            path, where, "ordinate_axis_units_lab", np.asarray(ds["data"]).real, num, q
        ) + 1j * units_num.convert(
            path, where, "ordinate_axis_units_lab", np.asarray(ds["data"]).imag, num, q
        )
        if not blank(den_unit):
            from .._units import factor

            try:
                H = H / factor(str(den_unit), "f")
            except ValueError as e:
                fail(path, f"{where}: field `orddenom_axis_units_lab`: {e}")
        rsp = (_int(path, where, ds, "rsp_node"), _int(path, where, ds, "rsp_dir"))
        ref = (_int(path, where, ds, "ref_node"), _int(path, where, ds, "ref_dir"))
        sign = (-1.0 if rsp[1] < 0 else 1.0) * (-1.0 if ref[1] < 0 else 1.0)
        chans.append((where, q, (rsp[0], abs(rsp[1])), (ref[0], abs(ref[1])), omega, sign * H))
    if not chans:
        fail(
            path,
            "no dataset 58 FRFs (function type 4)."
            + (" " + " ".join(unmapped) if unmapped else ""),
        )
    kinds = {c[1] for c in chans}
    if len(kinds) > 1:
        fail(
            path,
            f"{chans[0][0]}: field `ordinate_spec_data_type`: the file mixes "
            f"{', '.join(_KIND_OF[k] for k in sorted(kinds))}; give one kind of FRF per file.",
        )
    outs, ins = [], []
    for c in chans:
        outs += [c[2]] if c[2] not in outs else []
        ins += [c[3]] if c[3] not in ins else []
    omega = chans[0][4]
    H = np.full((omega.size, len(outs), len(ins)), np.nan + 0j)
    for where, _, o, r, w, h in chans:
        if w.shape != omega.shape or not np.allclose(w, omega, rtol=1e-9):
            fail(
                path,
                f"{where}: field `x` (frequencies) differs from {chans[0][0]}; all FRFs "
                "of one file must share the frequency lines.",
            )
        H[:, outs.index(o), ins.index(r)] = h
    gaps = [
        (dof_label(*o), dof_label(*r))
        for o in outs
        for r in ins
        if np.isnan(H[0, outs.index(o), ins.index(r)])
    ]
    if gaps:
        fail(
            path,
            "missing FRF(s) for response/reference "
            + ", ".join(f"{a}/{b}" for a, b in gaps)
            + ": give every response at every reference (dataset 58, fields rsp_node/ref_node).",
        )
    q = chans[0][1]
    si_unit = {"x": "m/N", "v": "m/s/N", "a": "m/s^2/N"}[q]
    said = units_num.file.get(q, [])
    info = dict(
        units={"H": si_unit},
        file_units={} if said == [_units.SI[q]] else {"H": ", ".join(said) + " (numerator)"},
        dofs=tuple(dof_label(*k) for k in outs),
        forces=tuple(dof_label(*k) for k in ins),
        unmapped=tuple(unmapped),
        source=f"{os.fspath(path)} (universal file, dataset 58 FRFs)",
    )
    return omega, H, _KIND_OF[q], info


def write_frf(path, frf):
    pyuff = _pyuff()
    from .._units import SI

    H, w = np.asarray(frf.H), np.asarray(frf.omega)
    q = _Q_OF_KIND[frf.kind]
    p, r = H.shape[1:]
    outs = _dof_keys(frf.info, p)
    ins_labels = () if frf.info is None else frf.info.forces
    ins = [parse_dof(s) for s in ins_labels] if len(ins_labels) == r else []
    if not ins or any(k is None for k in ins):
        ins = [(j + 1, 1) for j in range(r)]
    sets = []
    for i, (on, od) in enumerate(outs):
        for j, (rn, rd) in enumerate(ins):
            sets.append(
                pyuff.prepare_58(
                    binary=1,
                    func_type=4,
                    rsp_node=on,
                    rsp_dir=od,
                    ref_node=rn,
                    ref_dir=rd,
                    data=H[:, i, j].astype(complex),
                    x=w / (2 * np.pi),
                    abscissa_spacing=0,
                    id1=f"H {dof_label(on, od)} / {dof_label(rn, rd)}",
                    abscissa_spec_data_type=18,
                    abscissa_axis_units_lab="Hz",
                    ordinate_spec_data_type=_SPEC_OUT[q],
                    ordinate_axis_units_lab=SI[q],
                    orddenom_spec_data_type=13,
                    orddenom_axis_units_lab="N",
                )
            )
    _write(path, sets)


# --- nodes and modes -------------------------------------------------------------------


def read_nodes(path) -> dict:
    out = {}
    for i, ds in enumerate(read_sets(path)):
        if ds.get("type") not in (15, 2411):
            continue
        where = _where(i, ds)
        try:
            nums = np.atleast_1d(ds["node_nums"]).astype(int)
            xyz = np.stack([np.atleast_1d(ds[c]).astype(float) for c in "xyz"], axis=1)
        except (KeyError, TypeError, ValueError) as e:
            fail(
                path,
                f"{where}: field `{getattr(e, 'args', ['node_nums'])[0]}` is missing "
                "or not numeric (nodes need node_nums, x, y, z).",
            )
        if xyz.shape[0] != nums.size:
            fail(path, f"{where}: field `x`: {xyz.shape[0]} coordinates for {nums.size} nodes.")
        for k, c in zip(nums.tolist(), xyz, strict=True):
            out[k] = c
    if not out:
        fail(path, "no node datasets (15 or 2411).")
    return out


def write_modes(path, modes, labels, nodes):
    """Modes as dataset 55 (complex eigenvalue, 3 translations per node), nodes as 2411."""
    pyuff = _pyuff()
    keys = [parse_dof(s) for s in labels]
    node_ids = sorted({k[0] for k in keys})
    sets = []
    if nodes is not None:
        ids = sorted(nodes)
        xyz = np.array([np.asarray(nodes[k], float).reshape(3) for k in ids])
        sets.append(
            pyuff.prepare_2411(
                node_nums=np.array(ids),
                def_cs=np.ones(len(ids), int),
                disp_cs=np.ones(len(ids), int),
                color=np.ones(len(ids), int),
                x=xyz[:, 0],
                y=xyz[:, 1],
                z=xyz[:, 2],
            )
        )
    for mode in modes:
        r = {d: np.zeros(len(node_ids), complex) for d in (1, 2, 3)}
        for (node, d), val in zip(keys, mode["shape"], strict=True):
            if d < 0:
                d, val = -d, -val
            if d not in (1, 2, 3):
                raise ValueError(
                    f"dataset 55 here stores translations only; DOF "
                    f"{dof_label(node, d)} is a rotation or scalar."
                )
            r[d][node_ids.index(node)] = val
        lam = mode["eigenvalue"]
        sets.append(
            pyuff.prepare_55(
                id1=f"mode {mode['number']}",
                id2=f"natural frequency {mode['natural_frequency_hz']:.8g} Hz",
                id3=f"damping ratio {mode['damping_ratio']:.8g}",
                model_type=1,
                analysis_type=3,
                data_ch=2,
                spec_data_type=8,
                data_type=5,
                n_data_per_node=3,
                r1=r[1],
                r2=r[2],
                r3=r[3],
                load_case=1,
                mode_n=mode["number"],
                eig=complex(lam),
                modal_a=1.0 + 0j,
                modal_b=0j,
                node_nums=np.array(node_ids),
            )
        )
    _write(path, sets)
