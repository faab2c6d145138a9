"""`_linalg`: one matrix at a time under vmap on CPU only; the same values as jnp.linalg."""

import jax
import jax.numpy as jnp
import numpy as np

import jaxvib  # noqa: F401  (float64)
from jaxvib import _linalg

A = jax.random.normal(jax.random.key(0), (5, 6, 4))


def test_batched_values_match_jnp_linalg():
    np.testing.assert_allclose(
        jax.jit(jax.vmap(_linalg.svdvals))(A), jnp.linalg.svd(A, compute_uv=False), rtol=1e-13
    )
    R = jax.jit(jax.vmap(_linalg.qr_r))(A)
    np.testing.assert_allclose(jnp.abs(R), jnp.abs(jnp.linalg.qr(A, mode="r")), atol=1e-13)


def _lowered(platform: str) -> str:
    fn = jax.jit(jax.vmap(_linalg.svdvals))
    return fn.trace(A).lower(lowering_platforms=(platform,)).as_text()


def test_one_matrix_at_a_time_only_on_cpu():
    # CPU: a loop over the batch (jaxlib's batched LAPACK kernels can deadlock there);
    # GPU: the backend's batched solver, no loop.
    assert "stablehlo.while" in _lowered("cpu")
    assert "stablehlo.while" not in _lowered("cuda")


def test_gradients_pass_through():
    g = jax.grad(lambda A: jnp.sum(jax.vmap(_linalg.svdvals)(A)))(A)
    g0 = jax.grad(lambda A: jnp.sum(jnp.linalg.svd(A, compute_uv=False)))(A)
    np.testing.assert_allclose(g, g0, rtol=1e-10)
