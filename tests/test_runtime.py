"""Process-wide settings applied by `import jaxvib`: the persistent compilation cache and
one CPU device per core. Each case runs in a fresh interpreter (they act before JAX
starts)."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

SRC = str(Path(__file__).resolve().parents[1] / "src")

PROBE = textwrap.dedent("""
    import json, jax, jaxvib
    print(json.dumps({"cache_dir": jax.config.jax_compilation_cache_dir,
                      "cpu_devices": len(jax.devices("cpu")),
                      "applied": {k: str(v) for k, v in jaxvib._runtime.applied.items()}}))
""")

# Identify one small record, counting the persistent-cache events of JAX's compiler.
IDENTIFY = textwrap.dedent("""
    import json, jax, jax.numpy as jnp, numpy as np
    from jax._src import monitoring
    import jaxvib as jv
    events = {"hits": 0, "misses": 0}
    def listen(event, **kw):
        if event == "/jax/compilation_cache/cache_hits": events["hits"] += 1
        if event == "/jax/compilation_cache/cache_misses": events["misses"] += 1
    monitoring.register_event_listener(listen)
    model = jv.systems.spring_mass_chain(n=3)
    x, v, a = np.random.default_rng(0).standard_normal((3, 200, 3))  # any data will do
    rec = jv.TimeRecord(jnp.arange(200.0), x, v, a, a @ model.M.T + v @ model.C.T + x @ model.K.T)
    sol = jax.jit(lambda r: jv.identify(r, jv.ConfigurationSpace(), throw=False))(rec)
    err = float(jnp.linalg.norm(sol.model.K - model.K) / jnp.linalg.norm(model.K))
    print(json.dumps(dict(events, K_error=err)))
""")


def _run(code: str, **env_overrides) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAXVIB_", "JAX_"))}
    env.pop("XLA_FLAGS", None)
    env["PYTHONPATH"] = SRC
    # Never the user's own ~/.cache: the default folder goes under this run's temporary one.
    env["XDG_CACHE_HOME"] = os.path.join(os.environ.get("JAXVIB_CACHE_DIR", "/tmp"), "xdg")
    env.update(env_overrides)
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_cache_is_on_by_default_in_a_per_user_folder(tmp_path):
    got = _run(PROBE, XDG_CACHE_HOME=str(tmp_path))
    assert got["cache_dir"] == str(tmp_path / "jaxvib" / "jax")
    assert (tmp_path / "jaxvib" / "jax").is_dir()
    assert _run(PROBE, XDG_CACHE_HOME=str(tmp_path), JAXVIB_CACHE="0")["cache_dir"] is None
    # A folder that cannot be created means no cache, not a failed import.
    (tmp_path / "file").write_text("")
    bad = _run(PROBE, JAXVIB_CACHE_DIR=str(tmp_path / "file" / "cache"))
    assert bad["cache_dir"] is None and "unavailable" in bad["applied"]["cache"]


def test_cache_moved_disabled_and_the_users_setting_wins(tmp_path):
    assert _run(PROBE, JAXVIB_CACHE_DIR=str(tmp_path / "c"))["cache_dir"] == str(tmp_path / "c")
    assert _run(PROBE, JAXVIB_CACHE_DIR=str(tmp_path), JAXVIB_NO_CACHE="1")["cache_dir"] is None
    mine = str(tmp_path / "mine")
    got = _run(PROBE, JAXVIB_CACHE_DIR=str(tmp_path / "c2"), JAX_COMPILATION_CACHE_DIR=mine)
    assert got["cache_dir"] == mine
    assert not (tmp_path / "c2").exists()


def test_second_process_reuses_the_persistent_cache(tmp_path):
    cache = tmp_path / "cache"
    # Every program is cached (a program near the 0.05 s threshold may be written by one
    # run and not the other); the user's threshold wins over jaxvib's.
    env = dict(JAXVIB_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    assert not cache.exists()  # the first process starts from nothing
    first = _run(IDENTIFY, **env)
    # It compiles and writes. (Its own few hits are programs it compiled twice: the eager
    # operations that `_uncertainty._selection_std` runs at trace time recompile tiny
    # programs, e.g. `jit_transpose`, that the process wrote a moment before.)
    assert first["misses"] > 0 and first["hits"] < first["misses"], first
    assert any(cache.iterdir())
    second = _run(IDENTIFY, **env)
    # Every program the first process wrote is read back; nothing new is written.
    assert second["hits"] >= first["misses"] and second["misses"] == 0, (first, second)
    assert second["K_error"] == first["K_error"] < 1e-8


def test_one_cpu_device_per_core_by_default():
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    assert _run(PROBE)["cpu_devices"] == cores  # the default
    assert _run(PROBE, JAXVIB_HOST_DEVICES="auto")["cpu_devices"] == cores
    assert _run(PROBE, JAXVIB_HOST_DEVICES="1")["cpu_devices"] == 1
    assert _run(PROBE, JAXVIB_HOST_DEVICES="3")["cpu_devices"] == 3
    # The user's own JAX setting wins over jaxvib's default and over JAXVIB_HOST_DEVICES.
    flags = "--xla_force_host_platform_device_count=5"
    assert _run(PROBE, XLA_FLAGS=flags, JAXVIB_HOST_DEVICES="3")["cpu_devices"] == 5
    assert _run(PROBE, JAX_NUM_CPU_DEVICES="4")["cpu_devices"] == 4


def test_bad_host_device_count_names_the_variable():
    env = dict(os.environ, PYTHONPATH=SRC, JAXVIB_HOST_DEVICES="many")
    out = subprocess.run(
        [sys.executable, "-c", "import jaxvib"], env=env, capture_output=True, text=True
    )
    assert out.returncode != 0
    assert "JAXVIB_HOST_DEVICES must be" in out.stderr


@pytest.mark.parametrize("count", [1, 3])
def test_use_host_devices_after_import(count):
    code = f"import jax, jaxvib as jv\njv.use_host_devices({count})\nprint(len(jax.devices('cpu')))"
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=dict(os.environ, PYTHONPATH=SRC),
        capture_output=True,
        text=True,
        check=True,
    )
    assert int(out.stdout) == count
