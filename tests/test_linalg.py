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


def test_cond_takes_each_elements_branch_and_ignores_the_rest_of_the_batch():
    from jaxvib import _lstsq

    rng = np.random.default_rng(0)
    Z = rng.standard_normal((4, 40, 5))
    Z[1, :, 4] = Z[1, :, 3]  # one rank-deficient problem in the batch
    U = jnp.asarray(rng.standard_normal((40, 2)))
    batched = jax.jit(jax.vmap(lambda z: _lstsq.solve(z, U)))
    sols = batched(jnp.asarray(Z))
    np.testing.assert_array_equal(sols.rank, [5, 4, 5, 5])
    for i in range(4):  # the minimum-norm solution where deficient, else the exact solve
        ref = np.linalg.lstsq(Z[i], np.asarray(U), rcond=None)[0]
        np.testing.assert_allclose(sols.P[i], ref, rtol=1e-12, atol=1e-13)
    # A full-rank element's result does not depend on its batch companions.
    full = batched(jnp.asarray(Z[[0, 2, 3]]))
    np.testing.assert_array_equal(full.P, sols.P[jnp.array([0, 2, 3])])
    # Derivatives go through lax.cond.
    g = jax.grad(lambda z: jnp.sum(_lstsq.solve(z, U).P))(jnp.asarray(Z[0]))
    eps = 1e-6
    dz = np.zeros_like(Z[0])
    dz[3, 2] = eps
    fd = (
        jnp.sum(_lstsq.solve(jnp.asarray(Z[0] + dz), U).P)
        - jnp.sum(_lstsq.solve(jnp.asarray(Z[0] - dz), U).P)
    ) / (2 * eps)
    np.testing.assert_allclose(g[3, 2], fd, rtol=1e-6)
