"""Issue 18's reproducers (items 2, 4-10) as regression tests: each now gives a clear error,
a non-success result code, or (where the input is valid) the right answer."""

import io
import zipfile

import numpy as np
import pytest

import jaxvib as jv
from jaxvib._cli import main


# ---------------------------------------------------------------- 6: record files and CLI
def _good_arrays(m=41, n=2):
    t = np.linspace(0.0, 4.0, m)
    x = np.sin(np.outer(t, np.arange(1, n + 1)))
    return {"t": t, "x": x, "v": x, "a": x, "f": x}


def _write_bad(tmp_path, kind):
    """One damaged or unusual file per kind; returns its path."""
    good = tmp_path / "good.npz"
    np.savez(good, **_good_arrays())
    raw = good.read_bytes()
    if kind == "truncated_npz":
        p = tmp_path / "trunc.npz"
        p.write_bytes(raw[: len(raw) // 2])
    elif kind == "empty_npz":
        p = tmp_path / "empty.npz"
        p.write_bytes(b"")
    elif kind == "no_arrays_npz":
        p = tmp_path / "none.npz"
        np.savez(p)
    elif kind == "truncated_member_npz":
        # A valid zip whose x.npy member is cut short (EOFError / ValueError in numpy).
        buf = io.BytesIO()
        np.save(buf, _good_arrays()["x"])
        p = tmp_path / "member.npz"
        with zipfile.ZipFile(p, "w") as z:
            for k, v in _good_arrays().items():
                b = io.BytesIO()
                np.save(b, v)
                z.writestr(f"{k}.npy", b.getvalue() if k != "x" else buf.getvalue()[:90])
    elif kind == "directory_csv":
        p = tmp_path / "x.csv"
        p.mkdir()
    elif kind == "complex_npz":
        p = tmp_path / "cplx.npz"
        a = _good_arrays()
        a["x"] = a["x"] + 1j
        np.savez(p, **a)
    elif kind == "complex_csv":
        p = tmp_path / "cplx.csv"
        p.write_text("t,x1,v1,a1,f1\n0,1+2j,1,1,1\n1,2,2,2,2\n")
    elif kind == "binary_csv":
        p = tmp_path / "bin.csv"
        p.write_bytes(raw)
    elif kind == "npy_as_npz":
        p = tmp_path / "one.npz"
        with open(p, "wb") as fh:
            np.save(fh, np.zeros(3))
    elif kind == "text_npz":
        p = tmp_path / "text.npz"
        a = _good_arrays()
        a["x"] = np.array([["a", "b"]] * 41)
        np.savez(p, **a)
    else:
        raise AssertionError(kind)
    return p


BAD_FILES = [
    "truncated_npz",
    "empty_npz",
    "no_arrays_npz",
    "truncated_member_npz",
    "directory_csv",
    "complex_npz",
    "complex_csv",
    "binary_csv",
    "npy_as_npz",
    "text_npz",
]


@pytest.mark.parametrize("kind", BAD_FILES)
def test_every_reader_error_is_a_record_file_error(tmp_path, kind):
    p = _write_bad(tmp_path, kind)
    with pytest.raises(jv.RecordFileError) as e:
        jv.load_record(p)
    assert p.name in str(e.value)


@pytest.mark.parametrize("kind", BAD_FILES)
def test_cli_exit_code_2_on_bad_files(tmp_path, capsys, kind):
    p = _write_bad(tmp_path, kind)
    assert main(["identify", str(p), "--method", "configuration-space"]) == 2
    err = capsys.readouterr().err
    assert p.name in err and "Traceback" not in err


def test_record_file_error_names_the_field(tmp_path):
    p = _write_bad(tmp_path, "complex_npz")
    with pytest.raises(jv.RecordFileError, match="`x` is complex"):
        jv.load_record(p)


def test_cli_json_into_missing_directory_exit_2(tmp_path, capsys):
    p = tmp_path / "rec.npz"
    np.savez(p, **_good_arrays())
    out = tmp_path / "missing" / "out.json"
    assert main(["identify", str(p), "--method", "configuration-space", "--json", str(out)]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_csv_with_bom_and_latin1_comment_read(tmp_path):
    body = "t,x1,v1,a1,f1\n0,1,1,1,1\n1,2,2,2,2\n"
    p = tmp_path / "bom.csv"
    p.write_bytes(b"\xef\xbb\xbf" + body.encode())
    np.testing.assert_array_equal(jv.load_record(p).x, [[1.0], [2.0]])
    p = tmp_path / "latin1.csv"
    p.write_bytes("# Temperatur 23 °C, Prüfstand\n".encode("latin-1") + body.encode())
    np.testing.assert_array_equal(jv.load_record(p).t, [0.0, 1.0])
