import os

# The test processes run without the persistent compilation cache (it is opt-in; the cache
# tests start subprocesses with their own temporary folders), so they never write to the
# user's real cache.
os.environ.pop("JAXVIB_CACHE", None)
os.environ.pop("JAXVIB_CACHE_DIR", None)

import jax  # noqa: E402

# Strict numerics for every test: float64, and no silent rank promotion.
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

