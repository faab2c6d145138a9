"""Start-up: cold and warm persistent compilation cache for the commands users wait on.

Each command runs in a fresh process, first with an empty cache folder (cold: everything
compiles), then again with the folder the first run filled (warm), then with the cache
off (`JAXVIB_NO_CACHE=1`). Wall time of the whole process (imports included).
"""

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SRC = str(HERE.parent / "src")

RECORD = """
import jax.numpy as jnp, numpy as np, jaxvib as jv, sys
model = jv.systems.spring_mass_chain()
exc = jv.BangBang(jnp.ones(8), np.linspace(0.2, 0.9, 8) * 1.18, np.linspace(0.0, 5.0, 8))
rec = jv.simulate(model, exc, jnp.linspace(0.0, 200.0, 2001), simulator=jv.ZeroOrderHold())
jv.save_record(sys.argv[1], rec)
"""


def _time(cmd, env) -> float:
    t0 = time.perf_counter()
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=1800)
    dt = time.perf_counter() - t0
    if out.returncode not in (0, 1):  # reproduce exits 1 when a number disagrees
        raise RuntimeError(out.stderr[-2000:])
    return dt


def main(quick: bool = False) -> str:
    with tempfile.TemporaryDirectory() as tmp:
        base = {k: v for k, v in os.environ.items() if not k.startswith("JAXVIB_")}
        base["PYTHONPATH"] = SRC
        rec = str(Path(tmp) / "record.npz")
        subprocess.run(
            [sys.executable, "-c", RECORD, rec], env=dict(base, JAXVIB_NO_CACHE="1"), check=True
        )
        section = "table1" if quick else "transient"
        commands = {
            f"`jaxvib reproduce --section {section}`": [
                sys.executable,
                "-m",
                "jaxvib",
                "reproduce",
                "--section",
                section,
            ],
            "`jaxvib identify record.npz --method configuration-space`": [
                sys.executable,
                "-m",
                "jaxvib",
                "identify",
                rec,
                "--method",
                "configuration-space",
            ],
        }
        rows = []
        for i, (name, cmd) in enumerate(commands.items()):
            cache = str(Path(tmp) / f"cache{i}")
            env = dict(base, JAXVIB_CACHE_DIR=cache)
            cold = _time(cmd, env)
            warm = min(_time(cmd, env) for _ in range(2))
            off = _time(cmd, dict(base, JAXVIB_NO_CACHE="1"))
            files = sum(1 for _ in Path(cache).rglob("*") if _.is_file())
            rows.append((name, cold, warm, off, files))
    lines = [
        "## Start-up with the persistent compilation cache (bench_startup.py)",
        "",
        "Wall time of a fresh process (imports included). Cold: empty cache folder; warm: "
        "the folder the cold run filled (best of 2); off: `JAXVIB_NO_CACHE=1`.",
        "",
        "| command | cold cache (s) | warm cache (s) | cache off (s) | cold / warm | cache files |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, cold, warm, off, files in rows:
        lines.append(
            f"| {name} | {cold:.1f} | {warm:.1f} | {off:.1f} | {cold / warm:.1f} | {files} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    print(main(quick="--quick" in sys.argv))
