import atexit
import os
import shutil
import tempfile

# jaxvib's persistent compilation cache, in a fresh folder per test process (removed at
# exit), so a run never reads or writes the user's cache and runs are independent.
# JAXVIB_NO_CACHE=1 runs the suite without it; JAXVIB_TEST_CACHE_DIR=folder keeps one
# across runs. One CPU device per test process (xdist runs one process per core already);
# the all-core default is tested in subprocesses (test_runtime, test_study_scale). Set
# JAXVIB_HOST_DEVICES to run the suite otherwise.
os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)
os.environ["JAXVIB_CACHE_DIR"] = os.environ.get("JAXVIB_TEST_CACHE_DIR") or tempfile.mkdtemp(
    prefix="jaxvib-test-cache-"
)
if not os.environ.get("JAXVIB_TEST_CACHE_DIR"):
    atexit.register(shutil.rmtree, os.environ["JAXVIB_CACHE_DIR"], True)
os.environ.setdefault("JAXVIB_HOST_DEVICES", "1")

import jax  # noqa: E402

# Strict numerics for every test: float64, and no silent rank promotion.
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

