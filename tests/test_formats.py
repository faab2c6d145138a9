"""Record files beyond .npz/.csv: UFF (pyuff), MATLAB (scipy.io), HDF5 (h5py), strong motion
(quakeio); units to SI; modes, FRFs and nodes; `jaxvib identify FILE.uff`."""

import gc
import json
import warnings
import zipfile

import jax.numpy as jnp
import numpy as np
import pytest

import jaxvib as jv
from helpers import EIGHT_DIGITS, rel_err, simulate_zoh
from jaxvib._cli import main

pyuff = pytest.importorskip("pyuff")
h5py = pytest.importorskip("h5py")
sio = pytest.importorskip("scipy.io")

G = 9.80665
# 3 DOF, forces at DOFs 1 and 3 (so B is not square)
MODEL = jv.StructuralModel(
    M=np.diag([1.0, 2.0, 1.5]),
    C=np.array([[0.3, -0.1, 0.0], [-0.1, 0.4, -0.1], [0.0, -0.1, 0.2]]),
    K=np.array([[5.0, -2.0, 0.0], [-2.0, 6.0, -3.0], [0.0, -3.0, 4.0]]),
    B=np.eye(3)[:, [0, 2]],
)


def _pyuff_write(path, sets):
    """pyuff's own writer (its binary mode leaves file handles to the collector)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ResourceWarning)
        pyuff.UFF(str(path)).write_sets(sets, "add")
        gc.collect()
    return path


@pytest.fixture(scope="module")
def record():
    exc = jv.Multisine(
        jnp.array([[1.0, 0.5, 0.2], [0.3, -1.0, 0.7]]),
        jnp.array([0.3, 1.1, 2.9]),
        jnp.array([[0.0, 1.0, 2.0], [0.5, 2.5, 4.0]]),
    )
    rec = simulate_zoh(MODEL, exc, jnp.linspace(0.0, 40.0, 401))
    info = jv.RecordInfo(dofs=("3+X", "3+Y", "5+Z"))
    return jv.TimeRecord(rec.t, rec.x, rec.v, rec.a, rec.f, rec.B, info=info)


def _same(back, rec, rtol=0.0):
    for q in ("t", "x", "v", "a", "f", "B"):
        if getattr(rec, q) is None:
            assert getattr(back, q) is None, q
            continue
        want, got = np.asarray(getattr(rec, q)), np.asarray(getattr(back, q))
        assert got.shape == want.shape, q
        np.testing.assert_allclose(got, want, rtol=rtol, atol=0, err_msg=q)


# --- round trips: write, read, compare -------------------------------------------------


@pytest.mark.parametrize("ext", [".uff", ".unv", ".mat", ".h5", ".hdf5"])
def test_round_trip_keeps_data_labels_and_units(tmp_path, record, ext):
    path = tmp_path / f"rec{ext}"
    jv.save_record(path, record)
    back = jv.load_record(path)
    _same(back, record)
    assert back.info.dofs == ("3+X", "3+Y", "5+Z")
    assert dict(back.info.units) == {"x": "m", "v": "m/s", "a": "m/s^2", "f": "N"}
    assert dict(back.info.file_units) == {}  # the file said SI
    assert back.info.unmapped == ()
    if ext in (".uff", ".unv"):
        # each force acts at the node and direction of the DOF its B column names
        assert back.info.forces == tuple(
            record.info.dofs[int(np.argmax(np.asarray(record.B)[:, j]))] for j in range(2)
        )


def test_uff_round_trip_uneven_step_and_negative_forces(tmp_path):
    # dt = 1/30 is not exact in the header's %13.5e: the writer stores the abscissa itself
    t = np.arange(50) / 30.0
    rng = np.random.default_rng(1)
    rec = jv.TimeRecord(
        t, a=rng.normal(size=(50, 2)), f=rng.normal(size=(50, 1)), B=np.array([[0.0], [-1.0]])
    )
    jv.save_record(tmp_path / "r.uff", rec)
    back = jv.load_record(tmp_path / "r.uff", require=("a", "f"))
    _same(back, jv.TimeRecord(t, a=rec.a, f=-rec.f, B=np.array([[0.0], [1.0]])))


def test_record_info_is_static_metadata(record):
    """A record read from a file still goes through jit; info rides along unchanged."""
    import jax

    total = jax.jit(lambda r: jnp.sum(r.x))(record)
    np.testing.assert_allclose(total, np.sum(np.asarray(record.x)))
    assert jax.jit(lambda r: r)(record).info == record.info
    with pytest.raises(TypeError, match="`info` must be a jaxvib.RecordInfo"):
        jv.TimeRecord(record.t, x=record.x, info={"units": "m"})


def test_labels_and_units_survive_noise_and_sensor_selection(tmp_path, record):
    import jax

    jv.save_record(tmp_path / "r.h5", record)
    rec = jv.load_record(tmp_path / "r.h5")
    noisy = jv.GaussianNoise(relative=0.01)(rec, key=jax.random.key(0))
    assert noisy.info == rec.info
    two = jv.measure(rec, quantities=("a", "f"), dofs=[0, 2])
    assert two.info.dofs == ("3+X", "5+Z") and dict(two.info.units)["a"] == "m/s^2"


def test_long_hdf5_record_is_chunked(tmp_path):
    m = 100_000
    t = np.arange(m) * 1e-3
    rec = jv.TimeRecord(t, a=np.sin(np.outer(t, [1.0, 2.0, 3.0])))
    jv.save_record(tmp_path / "long.h5", rec)
    with h5py.File(tmp_path / "long.h5") as fh:
        assert fh["a"].chunks is not None
    back = jv.load_record(tmp_path / "long.h5", require=("a",))
    np.testing.assert_array_equal(back.a, rec.a)


# --- files written by the other libraries' own writers ---------------------------------


def _pyuff_58(q_spec, node, d, data, t, unit, **kw):
    return pyuff.prepare_58(
        binary=kw.pop("binary", 0),
        func_type=kw.pop("func_type", 1),
        rsp_node=node,
        rsp_dir=d,
        ref_node=0,
        ref_dir=0,
        data=data,
        x=t,
        abscissa_spacing=1,
        abscissa_spec_data_type=17,
        abscissa_axis_units_lab="s",
        ordinate_spec_data_type=q_spec,
        ordinate_axis_units_lab=unit,
        orddenom_spec_data_type=0,
        **kw,
    )


def test_uff_written_by_pyuff_gives_the_same_record(tmp_path, record):
    """pyuff's own writer (ASCII, single units per channel, a negative direction, units g
    and mm, a channel of unknown type and an FRF beside the time records)."""
    t = np.asarray(record.t)
    x, a, f = (np.asarray(getattr(record, q)) for q in "xaf")
    sets = [
        pyuff.prepare_2411(
            node_nums=np.array([3, 5]),
            def_cs=np.ones(2, int),
            disp_cs=np.ones(2, int),
            color=np.ones(2, int),
            x=np.array([0.0, 1.0]),
            y=np.zeros(2),
            z=np.zeros(2),
        ),
        _pyuff_58(8, 3, 1, 1e3 * x[:, 0], t, "mm", binary=1),
        _pyuff_58(8, 3, -2, -1e3 * x[:, 1], t, "mm", binary=1),
        _pyuff_58(8, 5, 3, 1e3 * x[:, 2], t, "mm", binary=1),
        _pyuff_58(12, 3, 1, a[:, 0] / G, t, "g", binary=1),
        _pyuff_58(12, 3, 2, a[:, 1] / G, t, "g", binary=1),
        _pyuff_58(1, 5, 3, a[:, 2], t, "m/s^2", binary=1),  # type "general": unit decides
        _pyuff_58(13, 3, 1, f[:, 0], t, "N", binary=1),  # B column 0 of example2 is DOF 1
        _pyuff_58(13, 5, 3, 1e-3 * f[:, 1], t, "kN", binary=1),
        _pyuff_58(5, 9, 1, np.ones_like(t), t, "C", binary=1),  # temperature
        _pyuff_58(12, 3, 1, np.ones(4, complex), np.arange(4.0), "m/s^2", func_type=4),
    ]
    B = np.asarray(record.B)
    assert np.argmax(B[:, 0]) == 0 and np.argmax(B[:, 1]) == 2  # as placed above
    path = tmp_path / "pyuff.uff"
    _pyuff_write(path, sets)
    back = jv.load_record(path, require=("x", "a", "f"))
    ref = jv.TimeRecord(record.t, x=record.x, a=record.a, f=record.f, B=record.B)
    _same(back, ref, rtol=1e-14)
    assert back.info.dofs == ("3+X", "3+Y", "5+Z")
    assert back.info.forces == ("3+X", "5+Z")
    assert dict(back.info.file_units) == {"x": "mm", "a": "g, m/s^2", "f": "N, kN"}
    text = " ".join(back.info.unmapped)
    assert "dataset 10" in text and "temperature" in text
    assert "dataset 11" in text and "frequency response function" in text


def test_uff_ascii_by_pyuff_reads_to_its_printed_digits(tmp_path, record):
    t, a = np.asarray(record.t), np.asarray(record.a)
    sets = [_pyuff_58(12, k + 1, 1, a[:, k], t, "m/s^2") for k in range(3)]
    _pyuff_write(tmp_path / "a.unv", sets)
    back = jv.load_record(tmp_path / "a.unv", require=("a",))
    assert rel_err(back.a, a) < 1e-10  # pyuff's ASCII doubles carry 12 digits


def test_mat_written_by_scipy_with_channels_as_rows_and_units(tmp_path, record):
    x, a, f = (np.asarray(getattr(record, q)) for q in "xaf")
    sio.savemat(
        tmp_path / "m.mat",
        {
            "t": np.asarray(record.t)[None, :],
            "x": 100 * x.T,
            "a": a.T / G,
            "f": f,
            "B": np.asarray(record.B),
            "units": {"x": "cm", "a": "g", "f": "N"},
            "dofs": np.array(["A", "B", "C"], dtype=object),
            "comment": "test rig 2",
        },
    )
    back = jv.load_record(tmp_path / "m.mat", require=("x", "a", "f"))
    _same(back, jv.TimeRecord(record.t, x=record.x, a=record.a, f=record.f, B=record.B), rtol=1e-14)
    assert back.info.dofs == ("A", "B", "C")
    assert dict(back.info.file_units) == {"x": "cm", "a": "g"}
    assert "`comment`" in back.info.unmapped[0]


def test_mat_v73_is_read_through_hdf5(tmp_path, record):
    """A MATLAB -v7.3 file is HDF5 with a 512-byte header and column-major arrays."""
    path = tmp_path / "v73.mat"
    with h5py.File(path, "w", userblock_size=512) as fh:
        fh["t"] = np.asarray(record.t)[None, :]  # MATLAB 1 x m, stored transposed
        fh["a"] = np.asarray(record.a).T / G
        units = fh.create_group("units")
        units["a"] = np.array([ord(c) for c in "g"], dtype=np.uint16)[:, None]
        fh["dofs"] = np.zeros((1, 3))  # stands in for a cell array of references
    head = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Tue Dec 15 2026 HDF5 schema"
    with open(path, "r+b") as fh:
        fh.write(head.ljust(116) + b"\0" * 8 + b"\x00\x02" + b"IM")
    back = jv.load_record(path, require=("a",))
    np.testing.assert_allclose(back.a, record.a, rtol=1e-14)
    assert dict(back.info.file_units) == {"a": "g"}
    assert "MATLAB v7.3" in back.info.source
    assert "variable `dofs`" in back.info.unmapped[0]


def test_hdf5_written_by_h5py_with_units(tmp_path, record):
    with h5py.File(tmp_path / "r.h5", "w") as fh:
        fh["t"] = np.asarray(record.t)
        fh["v"] = 1e3 * np.asarray(record.v)
        fh["v"].attrs["units"] = "mm/s"
        fh["f"] = np.asarray(record.f)
        fh["f"].attrs["units"] = "N"
        fh["B"] = np.asarray(record.B)
        fh.attrs["dofs"] = ["p1", "p2", "p3"]
        fh["temperature"] = np.ones(3)
    back = jv.load_record(tmp_path / "r.h5", require=("v", "f"))
    np.testing.assert_allclose(back.v, record.v, rtol=1e-14)
    assert back.info.dofs == ("p1", "p2", "p3")
    assert dict(back.info.file_units) == {"v": "mm/s"}
    assert "`temperature`" in back.info.unmapped[0]


# --- strong motion (CSMIP Volume 2, read by quakeio) ----------------------------------


def _v2_text(chan: int, comp: str, loc: str, accel, veloc, displ, dt: float) -> str:
    """A CSMIP Volume 2 channel file in the published layout: 25 text lines, 100 integer
    and 100 real header values, then accel (cm/sec2), veloc (cm/sec), displ (cm), 8 values
    of 10 characters per line."""
    m = len(accel)
    pk = lambda y: (float(np.max(np.abs(y))), float(np.argmax(np.abs(y)) * dt))
    text = [
        f"Corrected accelerogram   89324-S3015-15028.01        Chan {chan:2d}: {comp} Deg",
        "Processed by: California Geological Survey",
        "Structure: bridge, test fixture",
        "Record: synthetic",
        "Ferndale Earthquake: 01/28/15, 21:08",
        "Station No. 89324  40.503N, 124.101W",
        "Rio Dell - Hwy 101/Painter St. Overpass",
        f"Chan {chan:2d}: {comp} Deg  Sta Chn: {chan}  Location: {loc}",
        "Transducer: FBA-11",
        "Data: 16 bit",
        "Instr Period = 0.040 sec, damping = 0.70",
        "Processed: synthetic",
        "Bandpass filtered 0.10 - 25.0 Hz",
        f"Peak acceleration = {pk(accel)[0]:.3f} cm/sec2 at {pk(accel)[1]:.3f} sec",
        f"Peak velocity = {pk(veloc)[0]:.3f} cm/sec at {pk(veloc)[1]:.3f} sec",
        f"Peak displacement = {pk(displ)[0]:.3f} cm at {pk(displ)[1]:.3f} sec",
        "Initial velocity = 0.000 cm/sec; Initial displacement = 0.000 cm ",
    ]
    text += ["Comment line"] * (25 - len(text))
    ints = "".join(f"{0:5d}" for _ in range(16))
    text += [ints] * 6 + ["".join(f"{0:5d}" for _ in range(4))]
    reals = "".join(f"{0.0:10.3f}" for _ in range(8))
    text += [reals] * 12 + ["".join(f"{0.0:10.3f}" for _ in range(4))]

    def block(y, what, unit):
        lines = [f"{m:6d} points of {what} data equally spaced at {dt:.3f} sec, in {unit}."]
        for i in range(0, m, 8):
            lines.append("".join(f"{v:10.4f}" for v in y[i : i + 8]))
        return lines

    text += block(accel, "accel", "cm/sec2") + block(veloc, "veloc", "cm/sec")
    text += block(displ, "displ", "cm")
    return "\n".join(text) + "\n"


@pytest.fixture(scope="module")
def motions():
    pytest.importorskip("quakeio")
    rng = np.random.default_rng(3)
    m, dt = 203, 0.01
    t = np.arange(m) * dt
    out = {}
    for chan, comp, loc in (
        (7, "360", "Deck, center"),
        (3, "90", "Free field"),
        (9, "360", "Deck, south end"),
    ):
        w = rng.uniform(5, 15)
        out[chan] = (
            comp,
            loc,
            np.round(100 * np.sin(w * t), 4),
            np.round(10 * np.cos(w * t), 4),
            np.round(np.sin(2 * w * t), 4),
        )
    return dt, out


def test_csmip_v2_channel_in_cm_is_read_in_si(tmp_path, motions):
    dt, ch = motions
    comp, loc, acc, vel, dis = ch[7]
    assert loc == "Deck, center"  # quakeio keeps the words, not the punctuation
    path = tmp_path / "CHAN007.V2"
    path.write_text(_v2_text(7, comp, loc, acc, vel, dis, dt))
    rec = jv.load_record(path, require=("x", "v", "a"))
    np.testing.assert_allclose(rec.t, np.arange(acc.size) * dt, rtol=1e-14)
    np.testing.assert_allclose(rec.a[:, 0], acc / 100, rtol=1e-14)
    np.testing.assert_allclose(rec.v[:, 0], vel / 100, rtol=1e-14)
    np.testing.assert_allclose(rec.x[:, 0], dis / 100, rtol=1e-14)
    assert dict(rec.info.file_units) == {"x": "cm", "v": "cm/sec", "a": "cm/sec2"}
    assert rec.info.dofs == ("chan 7 (360 deg, Deck center)",)


def test_csmip_event_archive_maps_channels_to_dofs(tmp_path, motions):
    dt, ch = motions
    path = tmp_path / "event.zip"
    with zipfile.ZipFile(path, "w") as z:
        for chan, (comp, loc, acc, vel, dis) in ch.items():
            z.writestr(f"CHAN{chan:03d}.V2", _v2_text(chan, comp, loc, acc, vel, dis, dt))
    rec = jv.load_record(path, require=("a",))
    assert [d.split(" (")[0] for d in rec.info.dofs] == ["chan 3", "chan 7", "chan 9"]
    np.testing.assert_allclose(rec.a, np.stack([ch[c][2] for c in (3, 7, 9)], 1) / 100, rtol=1e-14)
    deck = rec.select([1, 2])  # the structure's channels; labels follow
    assert deck.info.dofs == rec.info.dofs[1:]


def test_strong_motion_channels_of_different_length_are_refused(tmp_path, motions):
    dt, ch = motions
    path = tmp_path / "event.zip"
    with zipfile.ZipFile(path, "w") as z:
        for k, (chan, (comp, loc, acc, vel, dis)) in enumerate(ch.items()):
            cut = slice(None, None if k else -10)
            z.writestr(
                f"CHAN{chan:03d}.V2", _v2_text(chan, comp, loc, acc[cut], vel[cut], dis[cut], dt)
            )
    with pytest.raises(jv.RecordFileError, match=r"channel .*CHAN0*7.*accel\.shape"):
        jv.load_record(path, require=("a",))


def test_csmip_header_fields_do_not_leak_between_files(tmp_path, motions):
    """quakeio's header parser keeps a shared dict; a file without the peak-acceleration
    line (the units; quakeio's sequential parse then finds no later field either) must
    fail, not inherit the previous file's units and time step."""
    dt, ch = motions
    comp, loc, acc, vel, dis = ch[7]
    text = _v2_text(7, comp, loc, acc, vel, dis, dt)
    (tmp_path / "good.v2").write_text(text)
    jv.load_record(tmp_path / "good.v2", require=("a",))
    lines = text.splitlines(keepends=True)
    bad = [
        ln if not ln.startswith("Peak acceleration") else "Peak (not recorded)\n" for ln in lines
    ]
    (tmp_path / "nounits.v2").write_text("".join(bad))
    with pytest.raises(
        jv.RecordFileError, match=r"nounits\.v2: .*field `(accel\.units|time_step)`.* missing"
    ):
        jv.load_record(tmp_path / "nounits.v2", require=("a",))
    (tmp_path / "cut.v2").write_text("".join(lines[:30]))
    with pytest.raises(jv.RecordFileError, match=r"channel file cut\.v2: cannot read"):
        jv.load_record(tmp_path / "cut.v2", require=("a",))


# --- bad and partial files name the dataset and the field ------------------------------


@pytest.mark.parametrize(
    "sets, pattern",
    [
        (
            [
                _pyuff_58(12, 1, 1, np.ones(5), np.arange(5.0), "m/s"),
            ],
            r"dataset 1 \(type 58.*field `ordinate_axis_units_lab`: unit 'm/s' is a velocity",
        ),
        (
            [
                _pyuff_58(12, 1, 1, np.ones(5), np.arange(5.0), "furlong"),
            ],
            r"dataset 1.*`ordinate_axis_units_lab`: unit 'furlong' is not a unit",
        ),
        (
            [
                _pyuff_58(12, 1, 1, np.ones(5), np.arange(5.0), "g"),
                _pyuff_58(12, 2, 1, np.ones(5), 0.5 * np.arange(5.0), "g"),
            ],
            r"dataset 2 .*`abscissa_min`/`abscissa_inc`",
        ),
        (
            [
                _pyuff_58(12, 1, 1, np.ones(5), np.arange(5.0), "g"),
                _pyuff_58(12, 2, 1, np.ones(6), np.arange(6.0), "g"),
            ],
            r"dataset 2 .*field `num_pts`",
        ),
        (
            [
                _pyuff_58(12, 1, 1, np.ones(5), np.arange(5.0), "g"),
                _pyuff_58(13, 4, 3, np.ones(5), np.arange(5.0), "N"),
            ],
            r"dataset 2 .*`rsp_node`/`rsp_dir`: the force acts at DOF 4\+Z",
        ),
        (
            [
                _pyuff_58(12, 1, 1, np.ones(5), np.arange(5.0), "g"),
                _pyuff_58(12, 1, 1, np.ones(5), np.arange(5.0), "g"),
            ],
            r"dataset 2 .*a second a record at DOF 1\+X \(first in dataset 1",
        ),
        (
            [
                _pyuff_58(12, 1, 1, np.ones(5), np.arange(5.0), "g"),
                _pyuff_58(12, 2, 1, np.ones(5), np.arange(5.0), "g"),
                _pyuff_58(8, 1, 1, np.ones(5), np.arange(5.0), "m"),
            ],
            r"dataset 3 .*x is recorded at DOFs 1\+X but not at 2\+X",
        ),
        (
            [_pyuff_58(5, 1, 1, np.ones(5), np.arange(5.0), "C")],
            r"no dataset 58 time records.*dataset 1 .*temperature",
        ),
    ],
    ids=[
        "wrong-kind-unit",
        "unknown-unit",
        "sampling",
        "length",
        "force-nowhere",
        "duplicate",
        "partial-dofs",
        "nothing-usable",
    ],
)
def test_bad_uff_names_dataset_and_field(tmp_path, sets, pattern):
    path = _pyuff_write(tmp_path / "bad.uff", sets)
    with pytest.raises(jv.RecordFileError, match=pattern) as e:
        jv.load_record(path, require=())
    assert str(path) in str(e.value)


def test_truncated_uff_is_a_record_file_error(tmp_path, record):
    jv.save_record(tmp_path / "r.uff", record)
    raw = (tmp_path / "r.uff").read_bytes()
    (tmp_path / "cut.uff").write_bytes(raw[: len(raw) // 3])
    with pytest.raises(jv.RecordFileError, match=r"cut\.uff: "):
        jv.load_record(tmp_path / "cut.uff")


@pytest.mark.parametrize(
    "content, pattern",
    [
        (
            {"t": np.arange(5.0), "a": np.ones((5, 2)), "units": {"a": "N"}},
            r"variable `units`: field `a`: unit 'N' is a force unit; `a` \(acceleration\)",
        ),
        (
            {"t": np.arange(5.0), "a": np.ones((5, 2)), "dofs": np.array(["p"], dtype=object)},
            r"variable `dofs` has 1 labels for 2 response channels",
        ),
        ({"t": np.arange(5.0), "a": np.ones((4, 2))}, r"`a` has 4 samples but `t` has 5"),
        ({"t": np.arange(5.0)}, r"missing field\(s\) a"),
    ],
    ids=["unit-kind", "labels", "length", "missing"],
)
def test_bad_mat_names_variable_and_field(tmp_path, content, pattern):
    sio.savemat(tmp_path / "bad.mat", content)
    with pytest.raises(jv.RecordFileError, match=pattern):
        jv.load_record(tmp_path / "bad.mat", require=("a",))


def test_bad_hdf5_names_dataset(tmp_path):
    with h5py.File(tmp_path / "bad.h5", "w") as fh:
        fh["t"] = np.arange(5.0)
        fh["a"] = np.ones((5, 1))
        fh["a"].attrs["units"] = "m/s"
    with pytest.raises(
        jv.RecordFileError, match=r"dataset `units`: field `a`: unit 'm/s' is a velocity"
    ):
        jv.load_record(tmp_path / "bad.h5", require=("a",))
    (tmp_path / "junk.h5").write_bytes(b"not hdf5 at all")
    with pytest.raises(jv.RecordFileError, match=r"junk\.h5: cannot read as HDF5"):
        jv.load_record(tmp_path / "junk.h5")


def test_unknown_extension_lists_the_formats(tmp_path):
    (tmp_path / "r.xyz").write_text("1")
    with pytest.raises(jv.RecordFileError, match=r"use one of .npz, .csv, .uff"):
        jv.load_record(tmp_path / "r.xyz")


# --- FRFs, nodes, modes, results -------------------------------------------------------


def test_frf_round_trip_and_pyuff_written_frf(tmp_path):
    w = np.linspace(0.1, 3.0, 40)
    H = np.asarray(jv.frequency_response(MODEL, w))
    frf = jv.FrequencyResponse(
        w, H, info=jv.RecordInfo(dofs=("1+X", "2+X", "4+Y"), forces=("1+X", "4+Y"))
    )
    jv.save_frf(tmp_path / "h.uff", frf)
    back = jv.load_frf(tmp_path / "h.uff")
    np.testing.assert_allclose(back.omega, w, rtol=1e-15)
    np.testing.assert_allclose(back.H, H, rtol=1e-15)
    assert back.kind == "receptance" and back.info.forces == ("1+X", "4+Y")
    # accelerance in g/N by pyuff's own writer, references in file order
    sets = [
        pyuff.prepare_58(
            binary=0,
            func_type=4,
            rsp_node=i + 1,
            rsp_dir=1,
            ref_node=1,
            ref_dir=1,
            data=-(w**2) * H[:, i, 0] / G,
            x=w / (2 * np.pi),
            abscissa_spacing=1,
            abscissa_spec_data_type=18,
            abscissa_axis_units_lab="Hz",
            ordinate_spec_data_type=12,
            ordinate_axis_units_lab="g",
            orddenom_spec_data_type=13,
            orddenom_axis_units_lab="N",
        )
        for i in range(3)
    ]
    _pyuff_write(tmp_path / "acc.uff", sets)
    acc = jv.load_frf(tmp_path / "acc.uff")
    assert acc.kind == "accelerance" and acc.H.shape == (40, 3, 1)
    assert dict(acc.info.units) == {"H": "m/s^2/N"}
    assert dict(acc.info.file_units) == {"H": "g (numerator)"}
    assert rel_err(acc.H[:, :, 0], -(w**2)[:, None] * H[:, :, 0]) < 1e-9
    np.testing.assert_allclose(acc.omega, w, rtol=1e-5)  # %13.5e even-spacing header


def test_bad_frf_files_name_dataset_and_field(tmp_path, record):
    jv.save_record(tmp_path / "time.uff", record)
    with pytest.raises(jv.RecordFileError, match=r"no dataset 58 FRFs.*dataset 1 .*time response"):
        jv.load_frf(tmp_path / "time.uff")
    w = np.linspace(1.0, 2.0, 5)
    sets = [
        pyuff.prepare_58(
            binary=0,
            func_type=4,
            rsp_node=1,
            rsp_dir=1,
            ref_node=1,
            ref_dir=1,
            data=np.ones(5, complex),
            x=w,
            abscissa_spacing=1,
            abscissa_spec_data_type=18,
            abscissa_axis_units_lab="Hz",
            ordinate_spec_data_type=spec,
            ordinate_axis_units_lab=unit,
            orddenom_spec_data_type=13,
        )
        for spec, unit in ((8, "m"), (12, "m/s^2"))
    ]
    _pyuff_write(tmp_path / "mixed.uff", sets)
    with pytest.raises(jv.RecordFileError, match=r"`ordinate_spec_data_type`: the file mixes"):
        jv.load_frf(tmp_path / "mixed.uff")


def test_nodes_from_15_and_2411(tmp_path):
    _pyuff_write(
        tmp_path / "n.uff",
        [
            pyuff.prepare_15(
                node_nums=np.array([1, 2]),
                def_cs=np.zeros(2, int),
                disp_cs=np.zeros(2, int),
                color=np.ones(2, int),
                x=np.array([0.0, 1.5]),
                y=np.zeros(2),
                z=np.array([0.0, 0.25]),
            ),
            pyuff.prepare_2411(
                node_nums=np.array([7]),
                def_cs=np.ones(1, int),
                disp_cs=np.ones(1, int),
                color=np.ones(1, int),
                x=np.array([3.0]),
                y=np.array([1.0]),
                z=np.array([2.0]),
            ),
        ],
    )
    nodes = jv.load_nodes(tmp_path / "n.uff")
    assert sorted(nodes) == [1, 2, 7]
    np.testing.assert_allclose(nodes[2], [1.5, 0.0, 0.25])
    np.testing.assert_allclose(nodes[7], [3.0, 1.0, 2.0])


def test_modes_to_uff55_read_by_pyuff_and_to_json(tmp_path):
    lam = np.asarray(MODEL.eigenvalues())
    dofs = ("1+X", "1+Y", "2+Z")
    jv.save_modes(tmp_path / "m.uff", MODEL, dofs=dofs, nodes={1: (0, 0, 0), 2: (1, 0, 0)})
    sets = pyuff.UFF(str(tmp_path / "m.uff")).read_sets()
    modes = [s for s in sets if s["type"] == 55]
    assert [s["type"] for s in sets].count(2411) == 1 and len(modes) == 3
    table = jv.mode_table(MODEL, dofs)
    # dataset 55 is ASCII with 6 significant digits (pyuff writes E13.5)
    for s, row in zip(modes, table, strict=True):
        np.testing.assert_allclose(s["eig"], row["eigenvalue"], rtol=1e-5)
        shape = np.array([s["r1"][0], s["r2"][0], s["r3"][1]])  # node 1 X, Y; node 2 Z
        np.testing.assert_allclose(shape, row["shape"], rtol=1e-5, atol=1e-5)
    up = np.sort(lam[lam.imag > 0].imag)
    np.testing.assert_allclose([m["eig"].imag for m in modes], up, rtol=1e-5)
    # the shapes are eigenvectors: (lam^2 M + lam C + K) phi = 0
    for row in table:
        z = row["eigenvalue"]
        Z = z**2 * np.asarray(MODEL.M) + z * np.asarray(MODEL.C) + np.asarray(MODEL.K)
        assert np.linalg.norm(Z @ row["shape"]) < 1e-10 * np.linalg.norm(Z)
    jv.save_modes(tmp_path / "m.json", MODEL, dofs=dofs)
    doc = json.loads((tmp_path / "m.json").read_text())
    assert doc["dofs"] == list(dofs)
    np.testing.assert_allclose([m["eigenvalue"]["imag"] for m in doc["modes"]], up, rtol=1e-12)
    np.testing.assert_allclose(
        [m["damping_ratio"] for m in doc["modes"]], [r["damping_ratio"] for r in table], rtol=1e-12
    )


def test_identification_results_to_hdf5_and_back(tmp_path, record):
    sol = jv.identify(record, jv.StateSpace())
    jv.save_results(tmp_path / "sol.h5", sol, meta={"method": "state-space"})
    back = jv.load_results(tmp_path / "sol.h5", sol)
    for nm in ("MinvK", "MinvC", "D1"):
        np.testing.assert_array_equal(getattr(back.model, nm), getattr(sol.model, nm))
    assert set(back.stats) == set(sol.stats)
    with h5py.File(tmp_path / "sol.h5") as fh:
        assert fh.attrs["method"] == "state-space"


def test_monte_carlo_result_to_hdf5_and_back(tmp_path):
    import jax

    s = jv.Study(
        model=jv.systems.spring_mass_chain(3),
        excitation=jv.BangBang(jnp.ones(3), np.array([0.25, 0.45, 0.7]), np.zeros(3)),
        ts=jnp.linspace(0.0, 100.0, 201),
        noise=jv.GaussianNoise(relative=0.01),
        identifier=jv.ConfigurationSpace(),
        simulator=jv.ZeroOrderHold(),
    )
    res = jv.monte_carlo(s, trials=8, key=jax.random.key(0), progress=False, chunk_size=8)
    jv.save_results(tmp_path / "mc.h5", res)
    back = jv.load_results(tmp_path / "mc.h5", res)
    np.testing.assert_array_equal(back.eigenvalues, res.eigenvalues)
    np.testing.assert_array_equal(back.estimates["K"], res.estimates["K"])
    with h5py.File(tmp_path / "mc.h5") as fh:
        assert fh["estimates/K"].shape == (8, 3, 3)  # one dataset per leaf, named by path
        assert "summary" in fh
    with pytest.raises(jv.RecordFileError, match=r"dataset `eigenvalues`: shape"):
        jv.load_results(tmp_path / "mc.h5", eqx_replace_eigs(res))


def eqx_replace_eigs(res):
    import equinox as eqx

    return eqx.tree_at(lambda r: r.eigenvalues, res, jnp.zeros((3, 6), complex))


# --- the command line ------------------------------------------------------------------


def test_identify_uff_state_space_end_to_end(tmp_path, capsys, record):
    path, out = tmp_path / "record.uff", tmp_path / "out.json"
    jv.save_record(path, record)
    rc = main(["identify", str(path), "--method", "state-space", "--json", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "units: x in m, v in m/s, a in m/s^2, f in N" in text
    assert "DOFs: 1=3+X, 2=3+Y, 3=5+Z" in text
    res = json.loads(out.read_text())
    ref = jv.StateSpaceModel.from_structural(MODEL)
    for nm in ("MinvK", "MinvC", "D1"):
        assert rel_err(res["matrices"][nm], getattr(ref, nm)) < EIGHT_DIGITS
    assert res["units"]["a"] == "m/s^2" and res["dofs"] == ["3+X", "3+Y", "5+Z"]


def test_identify_reports_bad_uff_with_exit_2(tmp_path, capsys):
    path = _pyuff_write(
        tmp_path / "bad.uff", [_pyuff_58(12, 1, 1, np.ones(5), np.arange(5.0), "m/s")]
    )
    rc = main(["identify", str(path), "--method", "chebyshev"])
    err = capsys.readouterr().err
    assert rc == 2 and "dataset 1" in err and "ordinate_axis_units_lab" in err
