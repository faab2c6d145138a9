"""Process-wide JAX settings that jaxvib applies once, when it is imported.

1. **Persistent compilation cache, on by default.** Compiled programs are stored on disk,
   so a second process (a rerun of `jaxvib reproduce`, a study resumed tomorrow) loads them
   instead of compiling again. Folder: `$JAXVIB_CACHE_DIR`, else
   `$XDG_CACHE_HOME/jaxvib/jax`, else `~/.cache/jaxvib/jax` (per user; it grows with every
   new program shape and may be deleted at any time). `JAXVIB_NO_CACHE=1` (or
   `JAXVIB_CACHE=0`) turns it off; `JAXVIB_CACHE_DIR` moves it. The user's own JAX settings
   win: with `JAX_COMPILATION_CACHE_DIR` (or `jax_compilation_cache_dir` set before
   `import jaxvib`), or with the cache disabled (`jax_enable_compilation_cache=False`),
   jaxvib leaves the cache alone. jaxvib also caches programs that compile in under JAX's
   default 1 s (its identifiers compile in ~0.1-0.5 s each), unless
   `JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS` is set. A folder that cannot be created
   (read-only home) means no cache, not an error.
2. **One CPU device per core, by default.** XLA shows a CPU as one device; a Monte Carlo
   study shards its trials over devices, so this is what makes a study use every core
   without the user knowing about host devices. If JAX has not started its backends yet
   and the user has not chosen a CPU device count (`JAX_NUM_CPU_DEVICES`,
   `jax_num_cpu_devices`, or `--xla_force_host_platform_device_count` in `XLA_FLAGS`),
   jaxvib sets `jax_num_cpu_devices` to the number of cores this process may use (its CPU
   affinity). `JAXVIB_HOST_DEVICES=1` turns it off (JAX's single CPU device), a positive
   integer asks for that many devices, `auto` (or unset) one per core. Effect on the
   user's process: `jax.devices("cpu")` lists that many devices (`jax.devices()` too when
   the CPU is the default backend); arrays and jitted functions still go to the first
   device unless placed elsewhere, so single-device code runs as before; nothing changes
   on a GPU backend, and no environment variable is changed (child processes are not
   affected). Threads: 17 in a process with one or two devices that ran a matrix product
   on each, 29 with eight (session 13, 2 cores).

   It was opt-in until session 13: `Study(identifier=OutputError())` (tests/
   test_output_error.py::test_study_runs_output_error_vmapped) stalled on two host devices
   in session 12 (0 % CPU for minutes; gdb: two XLA pool threads inside
   `lapack_dtrsm_ffi`). A mechanism that stalls so: jaxlib 0.10.2's batched LAPACK
   kernels hand the pieces of a large batch to the intra-op pool (`jax::ParallelBatchMap`;
   for `trsm` from roughly 2e5 multiply-adds per call) and block the calling pool thread
   until they are done, so with every pool thread blocked nothing runs the pieces. A
   standalone reproduction (`jax.vmap` of two triangular solves, 64 matrices of 32 x 32)
   runs at one call per 1-4 s of wall time with almost no CPU, on one device or two; 128
   matrices of 5 x 5 (below the split) run 200 calls in 4 s. `_linalg`'s wrappers loop
   over the batch one matrix at a time (a call on one matrix never splits), and since
   session 13 their derivative rules do too (before, `jvp`/`jacfwd` of a wrapper called
   the plain batched function: OutputError's sensitivities went through a batched `expm`
   and its triangular solves). Not established: that session 12's hang was this one (the
   batched calls of that study's 64-trial program were 128 x 5 x 5 stacks, below the split). A custom
   identifier that calls `jnp.linalg` under `vmap` directly should use `_linalg`.

Measured for these defaults (jaxlib 0.10.2, the shared 2-core machine; each command under
`timeout`):

- Two host devices, session 13 (load average 13-18): the OutputError study's block
  program (the `Study` of test_study_runs_output_error_vmapped, 64 trials) held 6 batched
  LAPACK calls before the derivative rules (`getrf` and `trsm` on 128 x 5 x 5 stacks:
  the `expm` inside `jacfwd` of the discretisation) and none after (all 8 on single
  matrices; counted in its lowered program). With the rules, that test passed 6 times in
  a row on `JAXVIB_HOST_DEVICES=2` (38-103 s each), and on two host devices
  tests/test_output_error.py (13 passed, 1404 s), test_subspace.py with
  test_subspace_painter.py (13 passed, 318 s), test_study.py with test_study_cli.py and
  test_study_scale.py (17 passed, 774 s) and test_runtime.py (7 passed) passed. Before the rules, the same test under
  `timeout 300` ran out of time twice (once compiling, once after pytest had reported a
  pass), and the study looped 20 times in one process without hanging: the stall is not
  reproducible on demand; the standalone kernel reproduction above is.
- Session 12 (load average 20-29): OutputError, Subspace, Chebyshev and StateSpace studies
  (the `tests/helpers.py` cases, 64 trials in blocks of 16 per device, both devices at
  once) 3, 5, 3 and 2 times, all trials successful, none hung; the Study, sweep, resume,
  CLI, two-process and contract Monte Carlo tests passed with `JAXVIB_HOST_DEVICES=auto`;
  the smaller OutputError study test hung in two runs (0 % CPU for over 2 minutes).
- Cache: test files run with the cache on in a fresh folder (runtime, Study and contract
  Monte Carlo, Chebyshev/modal/parametrised, CLI/identify/state-space cold and then warm
  from the same folder) and benchmark processes reusing a filled folder (bench_study,
  bench_startup) did not crash. Writing the cache cost 2.7 s against 111 s of
  compilation (2.4 %) in a study process.
- Worker crashes of the test suite (a segmentation fault or abort inside
  `put_executable_and_time`, and once inside `backend_compile_and_load` without the
  cache), session 15: not the cache. Each compiled XLA CPU program holds about 58 memory
  mappings until it is freed, JAX keeps every compiled program, and a long-lived xdist
  worker reached 49,000 mappings; at Linux's `vm.max_map_count` (65,530) the next mapping
  fails inside XLA. The crashing tests (tests/test_harmonic.py::test_symmetric_and_known_mass,
  tests/test_updating.py::test_subspace_block_close_to_n_recovers_theta, the same two in
  three full runs) pass alone and in their whole files. tests/conftest.py drops the
  compiled programs between tests past 30,000 mappings; the README tells users
  (`jax.clear_caches()`, or a higher limit).
"""

import os

import jax

_FLAG = "--xla_force_host_platform_device_count"
# Programs compiled faster than this are not worth a file (seconds); jaxvib's identifiers
# compile in ~0.1-0.5 s, below JAX's default of 1 s.
_MIN_COMPILE_SECONDS = 0.05

applied: dict[str, object] = {}


def _truthy(value: str | None) -> bool:
    return value is not None and value.strip().lower() not in ("", "0", "false", "no", "off")


def default_cache_dir() -> str:
    """The per-user folder of jaxvib's persistent compilation cache."""
    if os.environ.get("JAXVIB_CACHE_DIR"):
        return os.path.expanduser(os.environ["JAXVIB_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxvib", "jax")


def cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS reports it)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def backends_initialised() -> bool:
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):  # a future JAX without the private helper
        return False


def _setup_cache() -> None:
    if _truthy(os.environ.get("JAXVIB_NO_CACHE")):
        applied["cache"] = "disabled by JAXVIB_NO_CACHE"
        return
    flag = os.environ.get("JAXVIB_CACHE")
    if flag is not None and flag.strip() and not _truthy(flag):
        applied["cache"] = "disabled by JAXVIB_CACHE"
        return
    if jax.config.jax_compilation_cache_dir is not None:
        applied["cache"] = "the user's jax_compilation_cache_dir"
        return
    if not jax.config.jax_enable_compilation_cache:
        applied["cache"] = "disabled by the user's jax_enable_compilation_cache"
        return
    path = default_cache_dir()
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:  # read-only home, ...: run without the cache rather than fail
        applied["cache"] = f"unavailable ({path} cannot be created)"
        return
    jax.config.update("jax_compilation_cache_dir", path)
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", _MIN_COMPILE_SECONDS)
    try:  # a program compiled before `import jaxvib` initialised the cache without a folder
        from jax._src import compilation_cache

        if compilation_cache.is_initialized():
            compilation_cache.reset_cache()
    except (ImportError, AttributeError):
        pass
    applied["cache"] = path


def _setup_devices() -> None:
    requested = os.environ.get("JAXVIB_HOST_DEVICES", "").strip()
    if requested.lower() == "auto":
        count = cores()
    elif not requested:
        count = cores()  # the default: one CPU device per core
    else:
        try:
            count = int(requested)
        except ValueError:
            count = 0
        if count < 1:
            raise ValueError(
                f"JAXVIB_HOST_DEVICES must be 'auto' (one CPU device per core, the default) "
                f"or a positive integer (1 keeps JAX's single CPU device), got {requested!r}."
            )
    if backends_initialised():
        applied["host_devices"] = "JAX had already started"
        return
    if jax.config.jax_num_cpu_devices >= 0 or _FLAG in os.environ.get("XLA_FLAGS", ""):
        applied["host_devices"] = "the user's setting"
        return
    if count > 1:
        jax.config.update("jax_num_cpu_devices", count)
    applied["host_devices"] = count


def setup() -> None:
    """Apply both settings (called once by `import jaxvib`)."""
    _setup_cache()
    _setup_devices()
