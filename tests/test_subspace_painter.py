"""Subspace on a real earthquake record: the Painter Street Overpass (CSMIP CE89324,
Ferndale 2015; support accelerations in, deck accelerations out). No ground truth, so the
checks are physical: positive damping, finite standard errors, and a held-out prediction
better than the trivial static predictor (deck = least-squares combination of the
supports). Same setting as benchmarks/bench_subspace.py: 25 Hz, fit on 20-35 s (the onset
and first half of the strong motion), predict 35 s to the end."""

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
        here = Path(__file__).resolve()
        cands = [p / "shared" / "data" / NAME for p in here.parents]
    return next((p for p in cands if p.exists()), None)


PATH = _find()


@pytest.fixture(scope="module")
def split_record():
    signal = pytest.importorskip("scipy.signal")
    if PATH is None:
        pytest.skip(f"{NAME} not found (set JAXVIB_DATA to its folder)")
    d = np.load(PATH)
    t, u, y = d["t"], d["inputs"], d["outputs"]
    assert u.shape[1] == 3 and y.shape[1] == 3
    q = 4  # 100 Hz -> 25 Hz
    u = signal.decimate(u, q, ftype="fir", axis=0, zero_phase=True)
    y = signal.decimate(y, q, ftype="fir", axis=0, zero_phase=True)
    dt = (t[1] - t[0]) * q
    ts = np.arange(u.shape[0]) * dt
    k0, k1 = np.searchsorted(ts, 20.0), np.searchsorted(ts, 35.0)
    first = jv.TimeRecord(t=ts[k0:k1] - ts[k0], a=y[k0:k1], f=u[k0:k1])
    rest = jv.TimeRecord(t=ts[k1:] - ts[k1], a=y[k1:], f=u[k1:])
    return first, rest


def test_painter_street_modes_and_held_out_fit(split_record):
    first, rest = split_record
    sol = jv.identify(
        first,
        jv.Subspace(order=4, horizon=20, physical=False, standard_errors=True),
        throw=False,
    )
    assert sol.result == jv.RESULTS.successful
    unc = sol.uncertainty
    f = np.asarray(unc.frequencies) / (2 * np.pi)
    z = np.asarray(unc.damping_ratios)
    assert f.shape == (2,)
    # Physical modes: positive, moderate damping; finite, positive standard errors.
    assert np.all(z > 0) and np.all(z < 0.2), z
    for s in (unc.frequency_std, unc.damping_std):
        s = np.asarray(s)
        assert np.all(np.isfinite(s)) and np.all(s > 0), s
    # The fundamental lies in the band of published and peer estimates (3-5 Hz: periods
    # 0.2-0.33 s).
    assert 3.0 < f[0] < 5.0, f
    # Held out: better than the static predictor on every deck channel, and than the mean.
    real = jv.RealisationModel.from_stats(sol.stats)
    fit = np.asarray(jv.nrmse_fit(*jv.predict(real, rest)))
    G, *_ = np.linalg.lstsq(np.asarray(first.f), np.asarray(first.a), rcond=None)
    static = np.asarray(jv.nrmse_fit(np.asarray(rest.f) @ G, rest.a))
    assert np.all(fit > static), (fit, static)
    assert np.all(fit > 0), fit
