"""One JAX host device per CPU core, for sharding Monte Carlo trials on a CPU machine."""

import os
import re

_FLAG = "--xla_force_host_platform_device_count"


def _backends_initialised() -> bool:
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):  # a future JAX without the private helper
        return False


def use_host_devices(count: int | None = None) -> int:
    """Ask XLA for `count` CPU devices (default: one per core), so that
    [`jaxvib.monte_carlo`][] shards trials across all cores.

    It appends `--xla_force_host_platform_device_count=count` to the `XLA_FLAGS`
    environment variable, which XLA reads once, when JAX starts its backends. So call it
    **before any JAX computation** (right after `import jaxvib`, before creating an array or
    calling `jax.devices()`), or set the variable in the shell instead:
    `XLA_FLAGS=--xla_force_host_platform_device_count=2 python study.py`. On a GPU or a
    cluster (`jax.distributed.initialize()`) this is not needed: `monte_carlo` uses
    `jax.devices()` as they are.

    **Arguments:** `count`: number of host devices (default `os.cpu_count()`).

    **Returns:** the count requested. Raises `RuntimeError` when JAX has already started
    its backends with a different setting (the flag would be ignored silently otherwise).
    """
    count = (os.cpu_count() or 1) if count is None else int(count)
    if count < 1:
        raise ValueError(f"`count` must be a positive number of devices, got {count}.")
    flags = os.environ.get("XLA_FLAGS", "")
    current = re.search(_FLAG + r"=(\d+)", flags)
    if current is not None and int(current.group(1)) == count:
        return count
    if _backends_initialised():
        raise RuntimeError(
            "JAX has already initialised its backends, so the host device count can no "
            "longer change. Call jaxvib.use_host_devices() before any JAX computation, or "
            f"start Python with XLA_FLAGS={_FLAG}={count}."
        )
    flags = re.sub(_FLAG + r"=\d+", "", flags).strip()
    os.environ["XLA_FLAGS"] = f"{flags} {_FLAG}={count}".strip()
    return count
