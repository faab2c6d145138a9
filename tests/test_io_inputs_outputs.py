"""`load_record` on the inputs/outputs layout of strong-motion records (the Painter Street
Overpass file in shared/data): inputs -> f (measured input channels), outputs -> a."""

import os
from pathlib import Path

import numpy as np
import pytest

import jaxvib as jv

NAME = "painter_street_ferndale_2015.npz"


def _find():
    if os.environ.get("JAXVIB_DATA"):
        cands = [Path(os.environ["JAXVIB_DATA"]) / NAME]
    else:
        cands = [p / "shared" / "data" / NAME for p in Path(__file__).resolve().parents]
    return next((p for p in cands if p.exists()), None)


def test_painter_street_file_reads():
    path = _find()
    if path is None:
        pytest.skip(f"{NAME} not found (set JAXVIB_DATA to its folder)")
    rec = jv.load_record(path)
    d = np.load(path)
    np.testing.assert_array_equal(np.asarray(rec.t), d["t"])
    np.testing.assert_array_equal(np.asarray(rec.f), d["inputs"])
    np.testing.assert_array_equal(np.asarray(rec.a), d["outputs"])
    assert rec.x is None and rec.v is None
    assert rec.info.dofs == tuple(f"chan {c}" for c in d["output_channels"])
    assert rec.info.forces == tuple(f"chan {c}" for c in d["input_channels"])
    assert "support accelerations" in rec.info.unmapped[0]
    # Asking for quantities the layout does not hold is a clear error.
    with pytest.raises(jv.RecordFileError, match="missing field"):
        jv.load_record(path, require=("x", "a", "f"))


def _save(tmp_path, **arrays):
    path = tmp_path / "r.npz"
    np.savez(path, **arrays)
    return path


def test_layout_without_labels_and_errors(tmp_path):
    t = np.arange(50) * 0.01
    u, y = np.sin(t)[:, None], np.cos(t)[:, None] * np.ones((1, 2))
    rec = jv.load_record(_save(tmp_path, t=t, inputs=u[:, 0], outputs=y))
    assert rec.f.shape == (50, 1) and rec.a.shape == (50, 2)
    np.testing.assert_array_equal(rec.B, np.zeros((2, 1)))  # placeholder: not forces
    assert rec.info.dofs == ("outputs 1", "outputs 2")
    cases = [
        (dict(t=t, inputs=u), "has `inputs` but no `outputs`"),
        (dict(t=t, outputs=y), "has `outputs` but no `inputs`"),
        (dict(t=t, inputs=u, outputs=y, a=y), "mixes `inputs`/`outputs` with a"),
        (dict(t=t, inputs=u, outputs=y[:40]), "`outputs` has 40 samples but `t` has 50"),
        (dict(t=t, inputs=u, outputs=y, output_channels=np.arange(3)), "3 label"),
        (dict(t=t, inputs=u, outputs=y, extra=y), "unknown array"),
        (dict(inputs=u, outputs=y), "missing field t"),
        (dict(t=t, inputs=u * np.nan, outputs=y), "`inputs` contains NaN"),
        (dict(t=t, inputs=u + 1j, outputs=y), "`inputs` is complex"),
    ]
    for arrays, msg in cases:
        with pytest.raises(jv.RecordFileError, match=msg):
            jv.load_record(_save(tmp_path, **arrays))
