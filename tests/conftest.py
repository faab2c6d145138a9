import os

# The test processes never use the user's persistent compilation cache (it is opt-in; the
# cache tests start subprocesses with their own temporary folders).
os.environ.pop("JAXVIB_CACHE", None)
os.environ.pop("JAXVIB_CACHE_DIR", None)

# --- one persistent compilation cache per test run (suite time) ---
# The run's first process (the xdist controller, or the only process) makes a temporary
# folder; the xdist workers and the notebook kernels (nbmake) inherit it through the
# environment, so a program compiled by one process is loaded, not compiled again, by the
# others. Removed when the first process exits. JAXVIB_TEST_CACHE=0 runs without it.
if os.environ.get("JAXVIB_TEST_CACHE", "1") != "0":
    import atexit
    import shutil
    import tempfile

    if "JAXVIB_TEST_CACHE_DIR" not in os.environ:
        os.environ["JAXVIB_TEST_CACHE_DIR"] = tempfile.mkdtemp(prefix="jaxvib-test-cache-")
        atexit.register(shutil.rmtree, os.environ["JAXVIB_TEST_CACHE_DIR"], True)
    os.environ["JAXVIB_CACHE_DIR"] = os.environ["JAXVIB_TEST_CACHE_DIR"]
# --- end of the per-run cache block ---

import jax  # noqa: E402

# Strict numerics for every test: float64, and no silent rank promotion.
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

