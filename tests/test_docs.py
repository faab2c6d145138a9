"""The documentation site builds with warnings as errors: every docstring cross-reference
resolves, every README section, notebook and public name has its page."""

import os
import pathlib
import shutil
import subprocess
import sys

import pytest

yaml = pytest.importorskip("yaml")
pytest.importorskip("mkdocs")
pytest.importorskip("mkdocstrings")
pytest.importorskip("mkdocs_jupyter")

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _build(config: pathlib.Path, site: pathlib.Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1", PYTHONPATH=str(ROOT / "src"))
    return subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(config), "-d", str(site)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_docs_build_strict(tmp_path):
    out = _build(ROOT / "mkdocs.yml", tmp_path / "site")
    assert out.returncode == 0, out.stdout + out.stderr
    api = (tmp_path / "site" / "api" / "index.html").read_text()
    for name in ("load_record", "TimeRecord", "to_control", "identify", "simulate"):
        assert f'id="jaxvib.{name}"' in api, name
    assert 'href="#jaxvib.TimeRecord"' in api  # a docstring cross-reference, resolved
    for nb in sorted((ROOT / "notebooks").glob("*.ipynb")):
        page = (tmp_path / "site" / "notebooks" / nb.stem / "index.html").read_text()
        if "plt." in nb.read_text() or "plotting." in nb.read_text():
            assert "<img" in page, (
                f"{nb.name} plots but keeps no figure: run "
                f"`python tools/execute_notebooks.py notebooks/{nb.name}` and commit it"
            )
    guides = sorted((tmp_path / "site" / "guides").iterdir())
    assert any("quick-start" in g.name for g in guides)


def test_docs_build_fails_on_a_broken_reference(tmp_path):
    """The strict build is a real check: one unresolvable reference fails it."""
    docs = tmp_path / "docs"
    shutil.copytree(ROOT / "docs", docs)
    with open(docs / "ARCHITECTURE.md", "a") as fh:
        fh.write("\nSee [`jaxvib.NoSuchThing`][].\n")
    cfg = yaml.safe_load((ROOT / "mkdocs.yml").read_text())
    cfg["docs_dir"] = str(docs)
    cfg["hooks"] = [str(ROOT / "tools" / "mkdocs_hooks.py")]
    for plugin in cfg["plugins"]:
        if isinstance(plugin, dict) and "mkdocstrings" in plugin:
            plugin["mkdocstrings"]["handlers"]["python"]["paths"] = [str(ROOT / "src")]
    (tmp_path / "mkdocs.yml").write_text(yaml.safe_dump(cfg))
    out = _build(tmp_path / "mkdocs.yml", tmp_path / "site")
    assert out.returncode != 0
    assert "jaxvib.NoSuchThing" in out.stdout + out.stderr
