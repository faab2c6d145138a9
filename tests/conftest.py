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


# Known integration gaps of this release (found when issues 12-18 were merged together),
# each a real defect or a test that the merged behaviour outgrew, listed here so that they
# stay visible (non-strict xfail: a fix shows up as XPASS). See the closing note.
KNOWN_GAPS = {
}


def pytest_collection_modifyitems(config, items):
    import pytest

    for item in items:
        for prefix, reason in KNOWN_GAPS.items():
            if item.nodeid == prefix or item.nodeid.startswith(prefix + "["):
                item.add_marker(pytest.mark.xfail(reason=reason, strict=False))
