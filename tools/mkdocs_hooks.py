"""mkdocs hooks: the README's sections become the guide pages, the notebooks become pages,
and the API reference lists every name `jaxvib/__init__.py` re-exports, grouped by the
module it comes from. Generated at build time, so the site never drifts from its sources.
"""

import ast
import pathlib
import re

from mkdocs.plugins import event_priority
from mkdocs.structure.files import File

ROOT = pathlib.Path(__file__).resolve().parents[1]

# private module -> section of the API reference (unknown modules go to "Other")
SECTIONS = {
    "_model": "Models",
    "_record": "Records",
    "_io": "Record files",
    "_formats": "Record files",
    "_exchange": "Model exchange (python-control, scipy.signal)",
    "_excitation": "Excitations",
    "_simulate": "Simulation",
    "_measure": "Measurement and noise",
    "_identify": "Identification",
    "_solution": "Identification",
    "_harmonic": "Harmonic steady state",
    "_modal": "Modes and free-forced identification",
    "_study": "Monte Carlo studies",
    "_parametrised": "Physically parametrised models",
    "_updating": "Model updating and damage localisation",
    "_uncertainty": "Uncertainty",
    "_design": "Excitation design",
}
ORDER = list(dict.fromkeys(SECTIONS.values()))
_LINK = re.compile(r"\[([^\]]+)\]\((?!https?://|#)([^)]+)\)")


def _slug(title: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", title.lower()).strip("-")


def _readme_pages() -> list[tuple[str, str]]:
    text = (ROOT / "README.md").read_text()
    # links to repository files do not exist on the site: keep their text
    text = _LINK.sub(lambda m: m.group(1), text)
    parts = re.split(r"^## ", text, flags=re.M)
    pages = [("index.md", parts[0])]
    for k, part in enumerate(parts[1:], start=1):
        title = part.splitlines()[0].strip()
        pages.append((f"guides/{k:02d}-{_slug(title)}.md", "# " + part))
    return pages


def _public_names() -> dict[str, list[str]]:
    tree = ast.parse((ROOT / "src" / "jaxvib" / "__init__.py").read_text())
    groups: dict[str, list[str]] = {}
    for node in tree.body:
        if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module:
            section = SECTIONS.get(node.module.split(".")[0], "Other")
            for alias in node.names:
                if alias.asname == alias.name:  # explicit re-export
                    groups.setdefault(section, []).append(alias.name)
    return groups


def _api_page() -> str:
    groups = _public_names()
    lines = [
        "# API reference",
        "",
        "Every public name of `jaxvib` (as re-exported by `jaxvib/__init__.py`), from its "
        "docstring. Submodules: [`jaxvib.systems`](#jaxvib.systems) (the paper's "
        "structures) and [`jaxvib.plotting`](#jaxvib.plotting).",
        "",
    ]
    for section in ORDER + sorted(set(groups) - set(ORDER)):
        if section not in groups:
            continue
        lines += [f"## {section}", ""]
        for name in groups[section]:
            lines += [f"::: jaxvib.{name}", ""]
    for mod in ("systems", "plotting"):
        lines += [
            f"## `jaxvib.{mod}`",
            "",
            f"::: jaxvib.{mod}",
            "    options:",
            "      show_root_heading: true",
            "      members_order: alphabetical",
            "",
        ]
    return "\n".join(lines)


def on_config(config):
    guides = [
        {content.splitlines()[0].lstrip("# ").strip(): uri} for uri, content in _readme_pages()[1:]
    ]
    notebooks = [f"notebooks/{nb.name}" for nb in sorted((ROOT / "notebooks").glob("*.ipynb"))]
    config["nav"] = [
        {"Home": "index.md"},
        {"Guides": guides},
        {"Notebooks": notebooks},
        {"API reference": "api.md"},
        {"Architecture": "ARCHITECTURE.md"},
    ]
    return config


@event_priority(100)  # before mkdocs-jupyter turns the notebooks into pages
def on_files(files, config):
    for uri, content in _readme_pages() + [("api.md", _api_page())]:
        files.append(File.generated(config, uri, content=content))
    for nb in sorted((ROOT / "notebooks").glob("*.ipynb")):
        files.append(
            File(
                f"notebooks/{nb.name}",
                src_dir=str(ROOT),
                dest_dir=config["site_dir"],
                use_directory_urls=config["use_directory_urls"],
            )
        )
    return files
