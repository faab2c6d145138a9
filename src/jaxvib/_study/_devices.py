"""The number of JAX CPU devices, for sharding Monte Carlo trials on a CPU machine."""

import jax

from .. import _runtime


def use_host_devices(count: int | None = None) -> int:
    """Ask JAX for `count` CPU devices (default: one per core), so that
    [`jaxvib.monte_carlo`][] shards trials across them.

    `import jaxvib` already does this by default (one device per core; `JAXVIB_HOST_DEVICES`
    sets a count, `1` turns it off; see `jaxvib._runtime`); this function is for a process
    that turned it off or wants another count. JAX reads the setting (`jax_num_cpu_devices`) once, when
    it starts its backends: call it **before any JAX computation** (right after
    `import jaxvib`, before creating an array or calling `jax.devices()`). On a GPU or a cluster
    (`jax.distributed.initialize()`) this is not needed: `monte_carlo` uses `jax.devices()`
    as they are.

    **Arguments:** `count`: number of CPU devices (default: the cores this process may use).

    **Returns:** the count requested. Raises `RuntimeError` when JAX has already started
    its backends with a different count (the setting would be ignored otherwise).
    """
    count = _runtime.cores() if count is None else int(count)
    if count < 1:
        raise ValueError(f"`count` must be a positive number of devices, got {count}.")
    if _runtime.backends_initialised():
        if len(jax.devices("cpu")) == count:
            return count
        raise RuntimeError(
            "JAX has already initialised its backends, so the CPU device count can no "
            "longer change. Call jaxvib.use_host_devices() before any JAX computation, or "
            f"start Python with JAXVIB_HOST_DEVICES={count}."
        )
    jax.config.update("jax_num_cpu_devices", count)
    return count
