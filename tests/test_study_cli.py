"""`jaxvib study CONFIG.toml` end to end, and the import-time rule it relies on."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np

CONFIG = textwrap.dedent(
    """
    [model]
    system = "spring_mass_chain"
    args = { n = 3 }

    [excitation]
    kind = "BangBang"
    band = [0.2, 0.9]

    [sampling]
    dt = 0.5
    duration = 100.0
    simulator = "ZeroOrderHold"

    [noise]
    relative = 0.01
    on = ["x", "v", "a"]

    [identifier]
    kind = "ConfigurationSpace"

    [study]
    trials = 48
    seed = 0
    devices = 1

    [grid]
    noise_levels = [0.003, 0.03]
    """
)


def _env():
    env = dict(os.environ)
    src = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "src")
    env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
    env["MPLBACKEND"] = "Agg"
    return env


def test_import_does_not_initialise_jax_backends():
    # `use_host_devices` must be able to set the device count after `import jaxvib`.
    code = (
        "import jax._src.xla_bridge as xb\n"
        "def boom(*a, **k): raise SystemExit('backend initialised at import')\n"
        "xb.backends = boom\n"
        "import jaxvib, jaxvib.plotting\n"
        "print('ok')\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=_env(), check=False
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_study_cli_writes_results_summary_and_plots(tmp_path):
    cfg = tmp_path / "chain.toml"
    cfg.write_text(CONFIG)
    out_dir = tmp_path / "out"
    run = subprocess.run(
        [sys.executable, "-m", "jaxvib", "study", str(cfg), "--out", str(out_dir)],
        capture_output=True,
        text=True,
        env=_env(),
        check=False,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr
    for name in ("results.npz", "summary.json", "error_vs_noise_level.png", "histograms.png"):
        assert (out_dir / name).exists(), name
    summary = json.loads((out_dir / "summary.json").read_text())
    points = summary["points"]
    assert [p["settings"]["noise_level"] for p in points] == [0.003, 0.03]
    assert all(p["summary"]["successful"] == 48 for p in points)
    # Ten times the noise gives a clearly larger median error of K.
    med = [p["summary"]["matrix_relative_error"]["K"]["quantiles"][2] for p in points]
    assert med[1] > 5 * med[0], med
    with np.load(out_dir / "results.npz") as data:
        assert len(data.files) > 0
