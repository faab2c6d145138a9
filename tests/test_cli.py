"""The `jaxvib` command line: help on every command, and a reproduce section that passes."""

import os
import pathlib
import subprocess
import sys

import pytest

from jaxvib._cli import main

SRC = pathlib.Path(__file__).resolve().parents[1] / "src"


def test_help(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    assert "reproduce" in capsys.readouterr().out


def test_reproduce_help(capsys):
    with pytest.raises(SystemExit) as e:
        main(["reproduce", "--help"])
    assert e.value.code == 0
    assert "--section" in capsys.readouterr().out


def test_reproduce_table1_passes(capsys):
    assert main(["reproduce", "--section", "table1"]) == 0
    out = capsys.readouterr().out
    assert "Table 1" in out and "MISMATCH" not in out


def test_unknown_section_is_an_error(capsys):
    assert main(["reproduce", "--section", "no-such-section"]) == 2
    assert "unknown section" in capsys.readouterr().err


def test_python_dash_m_jaxvib_help():
    env = dict(os.environ, PYTHONPATH=str(SRC))
    out = subprocess.run(
        [sys.executable, "-m", "jaxvib", "--help"],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert "usage: jaxvib" in out.stdout
