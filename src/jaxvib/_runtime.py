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
   study shards its trials over devices, so this is what makes a study use every core. If
   JAX has not started its backends yet and the user has not chosen a CPU device count
   (`JAX_NUM_CPU_DEVICES`, `jax_num_cpu_devices`, or
   `--xla_force_host_platform_device_count` in `XLA_FLAGS`), jaxvib sets
   `jax_num_cpu_devices` to the number of cores this process may use (its CPU affinity).
   `JAXVIB_HOST_DEVICES=1` keeps JAX's single CPU device; a positive integer asks for that
   many; `auto` (the default) one per core. Effect on the user's process:
   `jax.devices("cpu")` lists that many devices (`jax.devices()` too when the CPU is the
   default backend); arrays and jitted functions still go to the first device unless
   placed elsewhere; nothing changes on a GPU backend, and no environment variable is changed (child processes are
   not affected). Every LAPACK call the identifiers make under `vmap` goes through
   `_linalg` (one matrix at a time on CPU): jaxlib's batched LAPACK kernels deadlocked when
   two CPU devices ran them at once (see `_linalg`). A custom identifier that calls
   `jnp.linalg` under `vmap` directly should use `JAXVIB_HOST_DEVICES=1` or `_linalg`.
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
    if requested.lower() in ("", "auto"):
        count = cores()
    else:
        try:
            count = int(requested)
        except ValueError:
            count = 0
        if count < 1:
            raise ValueError(
                f"JAXVIB_HOST_DEVICES must be 'auto' (one CPU device per core) or a positive "
                f"integer (1 keeps JAX's single CPU device), got {requested!r}."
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
