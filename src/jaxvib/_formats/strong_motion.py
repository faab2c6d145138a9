"""Strong-motion records through quakeio: CSMIP Volume 1/2/3 channel files (`.v1`, `.v2`,
`.v3`), CSMIP event archives (`.zip` of channel files) and NGA `.at2` files.

Each channel is one DOF. Volume 2 files carry corrected acceleration, velocity and
displacement (cm/s^2, cm/s, cm), so the record gets `a`, `v` and `x`; `.v1` and `.at2`
carry acceleration only. There are no force channels: ground (input) channels are DOFs
like the others; pick the structure's channels with `record.select(...)` (the labels in
`record.info.dofs` say which is which).
"""

import os
import zipfile

import numpy as np

from ._common import Units, fail, need

EXTENSIONS = (".v1", ".v2", ".v3", ".zip", ".at2")
_FORMAT = {
    ".v1": "csmip.v1",
    ".v2": "csmip.v2",
    ".v3": "csmip.v3",
    ".zip": "csmip.zip",
    ".at2": "nga.at2",
}
_SERIES = (("a", "accel"), ("v", "veloc"), ("x", "displ"))


def _label(meta, fallback: str) -> str:
    chan = meta.get("station_channel") or meta.get("channel") or fallback
    parts = [f"chan {str(chan).strip()}"]
    comp = str(meta.get("component") or "").strip()
    loc = str(meta.get("location_name") or "").strip()
    if comp:
        parts.append(f"{comp} deg" if comp.isdigit() else comp)
    if loc:
        parts.append(loc)
    return parts[0] + (f" ({', '.join(parts[1:])})" if len(parts) > 1 else "")


def _components(path, ext):
    quakeio = need("quakeio", "Reading strong-motion records (.v1, .v2, .v3, .zip, .at2)")
    try:
        got = quakeio.read(os.fspath(path), input_format=_FORMAT[ext])
    except zipfile.BadZipFile as e:
        fail(path, f"cannot read as a CSMIP event archive ({e}).")
    except Exception as e:  # quakeio's parsers raise AssertionError, ValueError, ...
        fail(
            path,
            f"cannot read as {_FORMAT[ext]} ({type(e).__name__}: {e}); is the "
            "header (lines 1-45) complete?",
        )
    if ext == ".zip":
        comps = [
            (f"{mkey}/{ckey}", c)
            for mkey, m in got.motions.items()
            for ckey, c in m.components.items()
        ]
        if not comps:
            fail(path, "the archive holds no .v1/.v2 channel files.")
        return comps
    if ext == ".at2":
        return [(os.path.basename(path), {"accel": got, "meta": {}})]
    return [(os.path.basename(path), got)]


def _chan_number(label: str) -> float:
    tok = label.split()[1] if len(label.split()) > 1 else ""
    return float(tok) if tok.isdigit() else float("inf")


def read_record(path):
    ext = os.path.splitext(os.fspath(path))[1].lower()
    units, chans = Units(), []
    for name, comp in _components(path, ext):
        meta = comp["meta"] if ext == ".at2" else comp
        where = f"channel file {dict.get(meta, 'file_name') or name}"
        series = {}
        for q, key in _SERIES:
            s = (
                comp["accel"]
                if (ext == ".at2" and key == "accel")
                else (None if ext == ".at2" else getattr(comp, key, None))
            )
            if s is None or len(np.atleast_1d(s.data)) == 0:
                continue
            data = np.asarray(s.data, dtype=float)
            dt = dict.get(s, "time_step")
            if dt is None or not np.isfinite(dt) or dt <= 0:
                fail(
                    path,
                    f"{where}: field `time_step` ('points of {key} data equally spaced "
                    f"at ...') is missing or not positive ({dt!r}).",
                )
            unit = dict.get(s, "units")
            if unit is None and ext != ".at2":
                fail(
                    path,
                    f"{where}: field `{key}.units` (the 'Peak {key}... = <value> "
                    "<units>' header line) is missing; cannot tell the units.",
                )
            series[q] = (units.convert(path, where, f"{key}.units", data, unit, q), float(dt))
        if "a" not in series:
            fail(path, f"{where}: no acceleration data.")
        chans.append((_label(meta, name), where, series))
    chans.sort(key=lambda c: _chan_number(c[0]))
    m, dt = chans[0][2]["a"][0].size, chans[0][2]["a"][1]
    for _lab, where, series in chans:
        for q, (vals, dtj) in series.items():
            if vals.size != m or not np.isclose(dtj, dt, rtol=1e-9):
                fail(
                    path,
                    f"{where}: field `{dict(_SERIES)[q]}.shape`/`time_step`: {vals.size} "
                    f"samples at {dtj} s, but {chans[0][1]} has {m} at {dt} s; every channel "
                    "of one record needs the same sampling.",
                )
    fields = {"t": np.arange(m) * dt}
    for q, _ in _SERIES:
        have = [q in c[2] for c in chans]
        if all(have):
            fields[q] = np.stack([c[2][q][0] for c in chans], axis=1)
    present = [q for q in ("x", "v", "a") if q in fields]
    si, given = units.info(present)
    kind = {".zip": "CSMIP event archive", ".at2": "NGA AT2"}.get(ext, f"CSMIP {ext[1:].upper()}")
    return fields, dict(
        units=si,
        file_units=given,
        dofs=tuple(c[0] for c in chans),
        unmapped=(),
        source=f"{os.fspath(path)} ({kind}, read by quakeio)",
    )
