"""Execute notebooks in place and keep their outputs, so a reader sees every figure.

    python tools/execute_notebooks.py                 # notebooks/*.ipynb
    python tools/execute_notebooks.py notebooks/07_new.ipynb --dpi 60

Figures are stored as PNG at a modest resolution (`--dpi`, default 70) to keep the files
small; execution timings and kernel ids are not recorded, so re-running on unchanged code
gives a small diff. The kernel imports jaxvib from `src/` of this checkout. CI still
executes every notebook afresh (nbmake); this script only refreshes the stored outputs.
"""

import argparse
import os
import pathlib
import sys
import time

import nbformat
from nbclient import NotebookClient

ROOT = pathlib.Path(__file__).resolve().parents[1]

# Run before the notebook's own cells and removed afterwards: the stored notebook is the
# author's, only with outputs.
_SETUP = (
    "%matplotlib inline\n"
    "%config InlineBackend.figure_formats = ['png']\n"
    "import matplotlib as _mpl\n"
    "_mpl.rcParams['figure.dpi'] = {dpi}\n"
    "_mpl.rcParams['savefig.dpi'] = {dpi}\n"
    "del _mpl"
)


def shrink_png(b64: str) -> str:
    """A PNG re-encoded with a 256-colour palette when that is smaller (plots have few
    colours; this typically cuts figures by a factor 3 with no visible change)."""
    import base64
    import io

    from PIL import Image

    raw = base64.b64decode(b64)
    img = Image.open(io.BytesIO(raw)).convert("RGB")
    buf = io.BytesIO()
    img.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(buf, "PNG", optimize=True)
    small = buf.getvalue()
    return base64.b64encode(small).decode() + "\n" if len(small) < len(raw) else b64


def shrink(nb) -> None:
    for cell in nb.cells:
        for out in cell.get("outputs", []):
            data = out.get("data", {})
            if "image/png" in data:
                data["image/png"] = shrink_png(data["image/png"])


def execute(path: pathlib.Path, *, dpi: int, timeout: int) -> float:
    nb = nbformat.read(path, as_version=4)
    setup = nbformat.v4.new_code_cell(_SETUP.format(dpi=dpi))
    nb.cells.insert(0, setup)
    t0 = time.perf_counter()
    NotebookClient(
        nb,
        timeout=timeout,
        kernel_name="python3",
        resources={"metadata": {"path": str(path.parent)}},
        record_timing=False,
    ).execute()
    nb.cells.pop(0)
    count = 0
    for cell in nb.cells:
        if cell.cell_type == "code":
            count += 1
            cell.execution_count = count
            for out in cell.get("outputs", []):
                if "execution_count" in out:
                    out["execution_count"] = count
            cell.metadata.pop("execution", None)
    nb.metadata.pop("widgets", None)
    shrink(nb)
    nbformat.write(nb, path)
    return time.perf_counter() - t0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("notebooks", nargs="*", type=pathlib.Path)
    p.add_argument("--dpi", type=int, default=70, help="PNG resolution (default 70)")
    p.add_argument("--timeout", type=int, default=1800, help="seconds per cell")
    p.add_argument(
        "--shrink-only", action="store_true", help="only re-encode stored figures, no execution"
    )
    args = p.parse_args(argv)
    paths = args.notebooks or sorted((ROOT / "notebooks").glob("*.ipynb"))
    if args.shrink_only:
        for path in paths:
            nb = nbformat.read(path, as_version=4)
            shrink(nb)
            nbformat.write(nb, path)
            print(f"{path.name}: {path.stat().st_size / 1024:.0f} KiB", flush=True)
        return 0
    os.environ["PYTHONPATH"] = os.pathsep.join(
        [str(ROOT / "src"), *filter(None, [os.environ.get("PYTHONPATH")])]
    )
    os.environ.setdefault("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    # The stored outputs are the reader's: full Monte Carlo counts, never the test suite's
    # quick ones (tests/conftest.py sets JAXVIB_NOTEBOOK_QUICK=1 for nbmake).
    os.environ.pop("JAXVIB_NOTEBOOK_QUICK", None)
    for path in paths:
        dt = execute(path, dpi=args.dpi, timeout=args.timeout)
        kib = path.stat().st_size / 1024
        print(f"{path.name}: executed in {dt:.0f} s, {kib:.0f} KiB", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
