"""Regressors shared by the least-squares identifiers."""

import jax.numpy as jnp
import numpy as np


def symmetric_basis(n: int) -> np.ndarray:
    """S (n, n, n(n+1)/2): S[:, :, l] is the l-th basis matrix of symmetric n x n matrices
    (upper triangle, row-major)."""
    iu = np.triu_indices(n)
    S = np.zeros((n, n, iu[0].size))
    for l, (i, j) in enumerate(zip(*iu, strict=True)):
        S[i, j, l] = 1.0
        S[j, i, l] = 1.0
    return S


def symmetric_unpack(theta, n: int):
    return jnp.einsum("ijl,l->ij", jnp.asarray(symmetric_basis(n)), theta)


def symmetric_design(blocks, n: int):
    """Design matrix for M q_j-type products with symmetric unknown matrices.

    For unknown symmetric matrices X_b (one per block q_b, each (m, n)), the equations
    sum_b X_b q_b[j] = u_j, stacked over rows (j, i), are D theta = vec(U) with
    D[(j, i), (b, l)] = sum_k q_b[j, k] S[k, i, l].
    """
    S = jnp.asarray(symmetric_basis(n))
    cols = [jnp.einsum("jk,kil->jil", q, S) for q in blocks]
    D = jnp.concatenate(cols, axis=2)
    m = blocks[0].shape[0]
    return D.reshape(m * n, -1)
