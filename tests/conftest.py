import atexit
import os
import shutil
import tempfile

# Tests never write to the user's real compilation cache: each test process (and the
# subprocesses it starts, which inherit the variable) uses a temporary one. Set before
# jaxvib is imported, which reads it.
if "JAXVIB_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="jaxvib-test-cache-")
    os.environ["JAXVIB_CACHE_DIR"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)

import jax  # noqa: E402

# Strict numerics for every test: float64, and no silent rank promotion.
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
