"""Strong-motion records through quakeio: CSMIP Volume 2 channel files (`.v2`) and CSMIP
event archives (`.zip` of channel files).

Each channel is one DOF. Volume 2 files carry corrected acceleration, velocity and
displacement (cm/s^2, cm/s, cm), so the record gets `a`, `v` and `x`. There are no force
channels: ground (input) channels are DOFs like the others; pick the structure's channels
with `record.select(...)` (the labels in `record.info.dofs` say which is which).

Not offered, though quakeio reads them: NGA `.at2` (quakeio 0.1.21 drops the last data
line: its `genfromtxt(..., skip_footer=1)`), CSMIP `.v1` (its headers give no units to
quakeio) and `.v3` (response spectra, not time series).
"""

import os
import zipfile

import numpy as np

from ._common import Units, fail, need

EXTENSIONS = (".v2", ".zip")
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


def _fresh_header(quakeio) -> None:
    # quakeio's header parser accumulates into a mutable default dict shared by every
    # call, so a field missing from one file would silently keep the previous file's
    # value (its units, its time step). Empty it before each channel file.
    defaults = quakeio.utils.parseutils.parse_sequential_fields.__defaults__
    if defaults and isinstance(defaults[0], dict):
        defaults[0].clear()


def _components(path, ext):
    quakeio = need("quakeio", "Reading strong-motion records (.v2, .zip)")
    from quakeio.parse.csmip import read_record_v2

    def one(name, archive=None):
        _fresh_header(quakeio)
        try:
            return read_record_v2(name, archive)
        except Exception as e:  # quakeio's parser raises AssertionError, ValueError, ...
            fail(
                path,
                f"channel file {os.path.basename(name)}: cannot read as CSMIP Volume 2 "
                f"({type(e).__name__}: {e}); is the header (lines 1-45) complete?",
            )

    if ext == ".v2":
        return [(os.path.basename(path), one(os.fspath(path)))]
    try:
        archive = zipfile.ZipFile(os.fspath(path))
    except (zipfile.BadZipFile, OSError) as e:
        fail(path, f"cannot read as a CSMIP event archive ({type(e).__name__}: {e}).")
    with archive:
        names = [n for n in archive.namelist() if n.lower().endswith(".v2")]
        if not names:
            fail(path, "the archive holds no .v2 channel files (CSMIP Volume 2).")
        return [(n, one(n, archive)) for n in names]


def _chan_number(label: str) -> float:
    tok = label.split()[1] if len(label.split()) > 1 else ""
    return float(tok) if tok.isdigit() else float("inf")


def read_record(path):
    ext = os.path.splitext(os.fspath(path))[1].lower()
    units, chans = Units(), []
    for name, comp in _components(path, ext):
        meta = comp
        where = f"channel file {os.path.basename(name)}"
        series = {}
        for q, key in _SERIES:
            s = getattr(comp, key, None)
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
            if unit is None:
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
    kind = "CSMIP event archive" if ext == ".zip" else "CSMIP Volume 2"
    return fields, dict(
        units=si,
        file_units=given,
        dofs=tuple(c[0] for c in chans),
        unmapped=(),
        source=f"{os.fspath(path)} ({kind}, read by quakeio)",
    )
