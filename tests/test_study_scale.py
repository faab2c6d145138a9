"""Studies at scale: one compiled program for all devices whatever the number of trials, the
all-core default, and a two-process `jax.distributed` study equal to one process."""

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest
from jax._src import monitoring

import jaxvib as jv
from jaxvib._study import _trials

sys.path.insert(0, str(Path(__file__).parent))
from test_study import KEY, study  # noqa: E402

SRC = str(Path(jv.__file__).resolve().parents[1])
TESTS = str(Path(__file__).parent)

_compiles: list[str] = []


def _listen(event, duration, **kw):
    if event == "/jax/core/compile/backend_compile_duration" and "_local" in kw.get("fun_name", ""):
        _compiles.append(kw["fun_name"])


monitoring.register_event_duration_secs_listener(_listen)


def _summary_close(a, b, rtol=1e-9):
    np.testing.assert_array_equal(a.result, b.result)
    np.testing.assert_allclose(a.eigenvalues, b.eigenvalues, rtol=rtol, atol=0)
    for nm in a.estimates:
        np.testing.assert_allclose(a.estimates[nm], b.estimates[nm], rtol=rtol, atol=0)
    ka, kb = (r.summary["matrix_relative_error"]["K"] for r in (a, b))
    for field in ("mean", "std", "quantiles", "mean_se", "std_se", "quantiles_se"):
        np.testing.assert_allclose(ka[field], kb[field], rtol=1e-7, atol=0)


def test_one_program_whatever_the_number_of_trials(monkeypatch):
    monkeypatch.setattr(_trials, "_PROGRAMS", {})
    _compiles.clear()
    ndev = len(jax.devices())
    runs = [
        jv.monte_carlo(study(), trials=t, key=KEY, chunk_size=48, progress=False)
        for t in (5, 48, 333)  # a warm-up, one chunk, several chunks with a padded last one
    ]
    # One program for all of this process's devices (a shard_map over them), counted by
    # JAX's own compile events.
    assert len(_compiles) == 1, _compiles
    assert [r.stats["programs_compiled"] for r in runs] == [1, 0, 0]
    assert runs[0].stats["devices"] == ndev
    assert runs[0].stats["compile_seconds"] > 0 and runs[2].stats["compile_seconds"] == 0
    assert runs[2].stats["run_seconds"] > 0 and runs[2].trials == 333
    np.testing.assert_array_equal(runs[2].eigenvalues[:48], runs[1].eigenvalues)
    # The default chunking does not depend on the number of trials either.
    a = jv.monte_carlo(study(), trials=7, key=KEY, progress=False)
    b = jv.monte_carlo(study(), trials=70, key=KEY, progress=False)
    assert a.stats["block"] == b.stats["block"] and b.stats["programs_compiled"] == 0
    np.testing.assert_array_equal(b.eigenvalues[:7], a.eigenvalues)


def test_progress_line_reports_compile_and_run_time(capsys, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_tqdm(name, *a, **k):
        if name == "tqdm":
            raise ImportError
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_tqdm)
    jv.monte_carlo(study(), trials=20, key=KEY, chunk_size=48, progress=True)
    err = capsys.readouterr().err
    assert "20/20 trials" in err and "compile" in err and "run" in err, err


ONE = textwrap.dedent("""
    import sys, json, jax, numpy as np
    sys.path.insert(0, {tests!r})
    import jaxvib as jv
    from test_study import KEY, study
    r = jv.monte_carlo(study(), trials=100, key=KEY, chunk_size=32, progress=False)
    k = r.summary["matrix_relative_error"]["K"]
    np.savez({out!r}, lam=r.eigenvalues, result=r.result, **r.estimates,
             **{{"K_" + f: k[f] for f in ("mean", "std", "quantiles", "mean_se", "std_se")}})
    print(json.dumps(dict(devices=r.stats["devices"], block=r.stats["block"])))
""")


def _env(**extra):
    drop = ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES", "JAXVIB_HOST_DEVICES")
    env = {k: v for k, v in os.environ.items() if k not in drop}
    env.update(PYTHONPATH=SRC, **extra)
    return env


def _as_result(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def test_all_core_setting_does_not_change_any_statistic(tmp_path):
    # One device here; a fresh process with jaxvib's default (one CPU device per core).
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    here = jv.monte_carlo(
        study(), trials=100, key=KEY, chunk_size=32, progress=False, devices=jax.devices()[:1]
    )
    assert here.stats["devices"] == 1
    out = tmp_path / "one.npz"
    code = ONE.format(tests=TESTS, out=str(out))
    run = subprocess.run(
        [sys.executable, "-c", code],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    assert json.loads(run.stdout.splitlines()[-1])["devices"] == cores
    one = _as_result(out)
    np.testing.assert_array_equal(one["result"], here.result)
    # Equal to rounding (XLA may vectorise differently on another device count).
    np.testing.assert_allclose(one["lam"], here.eigenvalues, rtol=1e-9, atol=0)
    for nm in ("M", "C", "K"):
        np.testing.assert_allclose(one[nm], here.estimates[nm], rtol=1e-9, atol=0)
    k = here.summary["matrix_relative_error"]["K"]
    for f in ("mean", "std", "quantiles", "mean_se", "std_se"):
        np.testing.assert_allclose(one["K_" + f], k[f], rtol=1e-7, atol=0)


DIST = textwrap.dedent("""
    import sys, json, jax, numpy as np
    pid, port, store, out = int(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4]
    jax.distributed.initialize(coordinator_address=f"127.0.0.1:{{port}}", num_processes=2,
                               process_id=pid, initialization_timeout=300)
    sys.path.insert(0, {tests!r})
    import jaxvib as jv
    from test_study import KEY, study
    kw = dict(trials=100, key=KEY, chunk_size=32, progress=False, path=store)
    part = jv.monte_carlo(study(), max_chunks=2, **kw)  # interrupted after two chunks
    full = jv.monte_carlo(study(), **kw)                # resumed
    sw = jv.sweep(study(), trials=40, key=KEY, chunk_size=32, progress=False,
                  noise_levels=[0.005, 0.02])
    np.savez(out, lam=full.eigenvalues, K=full.estimates["K"], result=full.result,
             sweep_K=np.stack([r.estimates["K"] for r in sw.results]))
    print(json.dumps(dict(part=part.trials, complete=full.complete, stats=full.stats)))
""")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_process_distributed_study_equals_one_process(tmp_path):
    code = DIST.format(tests=TESTS)
    port, store = str(_free_port()), str(tmp_path / "store")
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code, str(pid), port, store, str(tmp_path / f"p{pid}.npz")],
            env=_env(JAXVIB_HOST_DEVICES="1"),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for pid in (0, 1)
    ]
    outs = [p.communicate(timeout=900) for p in procs]
    for p, (_, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, err[-3000:]
    info = [json.loads(o.strip().splitlines()[-1]) for o, _ in outs]
    for i in info:
        assert i["part"] == 64 and i["complete"]
        assert i["stats"]["processes"] == 2 and i["stats"]["devices"] == 2
        assert i["stats"]["chunks_loaded"] == 2  # resumed from the lead process's chunks
    one = jv.monte_carlo(study(), trials=100, key=KEY, chunk_size=32, progress=False)
    sw = jv.sweep(
        study(), trials=40, key=KEY, chunk_size=32, progress=False, noise_levels=[0.005, 0.02]
    )
    for pid in (0, 1):  # every process gets the whole result
        got = _as_result(tmp_path / f"p{pid}.npz")
        np.testing.assert_array_equal(got["result"], one.result)
        np.testing.assert_allclose(got["lam"], one.eigenvalues, rtol=1e-9, atol=0)
        np.testing.assert_allclose(got["K"], one.estimates["K"], rtol=1e-9, atol=0)
        want = np.stack([r.estimates["K"] for r in sw.results])
        np.testing.assert_allclose(got["sweep_K"], want, rtol=1e-9, atol=0)
    assert sorted(p.name for p in (tmp_path / "store").glob("chunk_*.npz")) == [
        f"chunk_{i:06d}.npz" for i in range(4)
    ]
