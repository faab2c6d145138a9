"""`jaxvib identify FILE --method ...` and the record files it reads (`load_record`)."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

import jaxvib as jv
from helpers import EIGHT_DIGITS, rel_err, simulate_zoh
from jaxvib._cli import main

MODEL = jv.systems.example2()


def _simulate(amplitudes):
    exc = jv.Multisine(
        amplitudes, jnp.array([0.3, 1.1, 2.9]), jnp.array([[0.0, 1.0, 2.0], [0.5, 2.5, 4.0]])
    )
    return simulate_zoh(MODEL, exc, jnp.linspace(0.0, 40.0, 401))


@pytest.fixture(scope="module")
def record():
    return _simulate(jnp.array([[1.0, 0.5, 0.2], [0.3, -1.0, 0.7]]))


def _arrays(rec):
    return {q: np.asarray(getattr(rec, q)) for q in ("t", "x", "v", "a", "f")}


@pytest.mark.parametrize("ext", [".npz", ".csv"])
def test_identify_file_prints_and_writes_json(tmp_path, capsys, record, ext):
    path, out = tmp_path / f"rec{ext}", tmp_path / "out.json"
    jv.save_record(path, record)
    back = jv.load_record(path)
    np.testing.assert_array_equal(back.x, record.x)
    rc = main(
        [
            "identify",
            str(path),
            "--method",
            "configuration-space",
            "--symmetric",
            "--json",
            str(out),
        ]
    )
    text = capsys.readouterr().out
    assert rc == 0
    assert "K =" in text and "eigenvalues" in text and "condition number" in text
    res = json.loads(out.read_text())
    assert res["result"] == "successful" and res["stats"]["rank"] == 9
    assert rel_err(np.array(res["matrices"]["K"]), MODEL.K) <= EIGHT_DIGITS
    lam = np.array(res["eigenvalues"]["real"]) + 1j * np.array(res["eigenvalues"]["imag"])
    np.testing.assert_allclose(lam, MODEL.eigenvalues(), rtol=1e-8)


def test_state_space_and_csv_force_locations(tmp_path, capsys):
    # One force at DOF 2 written as column f1@2: B = I[:, [1]].
    full = _simulate(jnp.array([[0.0, 0.0, 0.0], [0.3, -1.0, 0.7]]))
    rec = jv.TimeRecord(full.t, full.x, full.v, full.a, full.f[:, 1:], np.eye(2)[:, 1:])
    path = tmp_path / "one.csv"
    jv.save_record(path, rec)
    assert "f1@2" in path.read_text().splitlines()[0]
    np.testing.assert_array_equal(jv.load_record(path).B, np.eye(2)[:, 1:])
    assert main(["identify", str(path), "--method", "state-space"]) == 0
    text = capsys.readouterr().out
    assert "MinvK" in text and "D1" in text and "rank 5 of 5" in text


def _expect_exit2(capsys, path, *words):
    rc = main(["identify", str(path), "--method", "state-space"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    for w in words:
        assert w in err, err


def test_bad_files_exit_2_naming_the_problem(tmp_path, capsys, record):
    arr = _arrays(record)
    np.savez(tmp_path / "missing.npz", **{k: v for k, v in arr.items() if k != "a"})
    _expect_exit2(capsys, tmp_path / "missing.npz", "missing field(s) a")
    nan = dict(arr, v=arr["v"].copy())
    nan["v"][5, 1] = np.nan
    np.savez(tmp_path / "nan.npz", **nan)
    _expect_exit2(capsys, tmp_path / "nan.npz", "`v` contains NaN", "sample 6")
    np.savez(tmp_path / "short.npz", **dict(arr, x=arr["x"][:-3]))
    _expect_exit2(capsys, tmp_path / "short.npz", "`x` has 398 samples but `t` has 401")
    t = arr["t"].copy()
    t[10] = t[9]
    np.savez(tmp_path / "times.npz", **dict(arr, t=t))
    _expect_exit2(capsys, tmp_path / "times.npz", "not strictly increasing")
    csv = tmp_path / "rec.csv"
    jv.save_record(csv, record)
    lines = csv.read_text().splitlines()
    (tmp_path / "ragged.csv").write_text("\n".join(lines[:5] + [lines[5].rsplit(",", 1)[0]]))
    _expect_exit2(capsys, tmp_path / "ragged.csv", "row 6 has 8 values", "unequal lengths")
    (tmp_path / "cols.csv").write_text(lines[0].replace("a2", "acc2") + "\n" + lines[1])
    _expect_exit2(capsys, tmp_path / "cols.csv", "unknown column 'acc2'")
    _expect_exit2(capsys, tmp_path / "none.npz", "no such file")
    rc = main(["identify", str(csv), "--method", "state-space", "--symmetric"])
    assert rc == 2 and "--symmetric applies only" in capsys.readouterr().err


def test_unidentifiable_record_exits_1_with_explanation(tmp_path, capsys, record):
    short = jv.TimeRecord(record.t[:5], record.x[:5], record.v[:5], record.a[:5], record.f[:5])
    jv.save_record(tmp_path / "short.npz", short)
    rc = main(["identify", str(tmp_path / "short.npz"), "--method", "configuration-space"])
    err = capsys.readouterr().err
    assert rc == 1 and "record at least 6 samples" in err


def test_chebyshev_method_reads_acceleration_only_file(tmp_path, capsys):
    # An acceleration-only record (t, a, f, B): the Chebyshev method needs nothing else and
    # prints the estimated initial conditions.
    model = jv.systems.spring_mass_chain(B=np.eye(8)[:, 7:8])
    x0 = 0.1 * np.arange(1, 9) / 8
    rec = jv.simulate(model, jv.Harmonic(jnp.ones(1), 0.5), jnp.linspace(0.0, 60.0, 801), x0=x0)
    path = tmp_path / "acc.npz"
    np.savez(path, t=rec.t, a=rec.a, f=rec.f, B=rec.B)
    out_json = tmp_path / "out.json"
    assert main(["identify", str(path), "--method", "chebyshev", "--json", str(out_json)]) == 0
    out = capsys.readouterr().out
    assert "MinvK" in out and "initial displacement" in out
    data = json.loads(out_json.read_text())
    np.testing.assert_allclose(data["initial_conditions"]["x0"], x0, atol=1e-8)
    ref = jv.StateSpaceModel.from_structural(model)
    np.testing.assert_allclose(
        np.asarray(data["matrices"]["MinvK"]), np.asarray(ref.MinvK), rtol=0, atol=1e-7
    )


def _random_force_file(tmp_path):
    model = jv.systems.spring_mass_chain(3, c=1.0, B=np.array([[0.0], [0.0], [1.0]]))
    ts = jnp.arange(800) * 0.5
    exc = jv.Sampled(ts, np.random.default_rng(0).normal(size=(800, 1)), interpolation="zoh")
    rec = simulate_zoh(model, exc, ts)
    path = tmp_path / "shaker.npz"
    jv.save_record(path, jv.TimeRecord(t=rec.t, a=rec.a, f=rec.f, B=rec.B))
    return model, path


def test_subspace_method_and_modes_command(tmp_path, capsys):
    model, path = _random_force_file(tmp_path)
    out = tmp_path / "sub.json"
    assert main(["identify", str(path), "--method", "subspace", "--json", str(out)]) == 0
    got = json.loads(out.read_text())
    ref = jv.StateSpaceModel.from_structural(model)
    assert rel_err(np.array(got["matrices"]["MinvK"]), ref.MinvK) < EIGHT_DIGITS
    capsys.readouterr()
    table = tmp_path / "modes.json"
    png = tmp_path / "stab.png"
    args = ["modes", str(path), "--orders", "2", "10", "--json", str(table), "--plot", str(png)]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "3 stable modes" in text and png.exists()
    lam = np.asarray(model.eigenvalues())[1::2]
    np.testing.assert_allclose(
        json.loads(table.read_text())["frequencies_rad_s"], np.abs(lam), rtol=1e-6
    )
    assert main(["modes", str(path), "--orders", "6", "4"]) == 2
