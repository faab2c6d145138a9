"""Lowest undamped modes of (K, M) with exact eigenvalue and eigenvector derivatives."""

import functools

import jax
import jax.numpy as jnp

from .. import _linalg

# Eigenvalue pairs closer than this (relative to the largest) are treated as repeated:
# the eigenvector derivative within their subspace is not defined and is set to zero.
_REPEATED = 1e-10


def _all_modes(K, M):
    # M^{-1/2} from the eigendecomposition of M (symmetric positive definite), then the
    # standard symmetric problem; Phi is M-orthonormal. Only LAPACK calls of _linalg, so
    # this runs one matrix at a time under vmap.
    d, U = _linalg.eigh((M + M.T) / 2)
    Mh = (U / jnp.sqrt(d)[None, :]) @ U.T
    Kt = Mh @ K @ Mh
    lam, V = _linalg.eigh((Kt + Kt.T) / 2)
    return lam, Mh @ V


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def lowest_modes(K, M, k: int):
    r"""The k lowest eigenpairs of $K\phi = \lambda M\phi$: `(lam, Phi)`, lam ascending
    (rad^2/s^2), Phi (n x k) with $\Phi^T M\Phi = I$.

    Derivatives (forward mode, exact, from all n modes):
    $d\lambda_j = \phi_j^T(dK - \lambda_j dM)\phi_j$ and
    $d\phi_j = \sum_{i\ne j}\phi_i\,\frac{\phi_i^T(dK-\lambda_j dM)\phi_j}{\lambda_j-\lambda_i}
    - \tfrac12\phi_j\,\phi_j^T dM\phi_j$. Within a repeated eigenvalue the eigenvector is
    not differentiable; those terms are dropped (set to zero) instead of returning inf.
    """
    lam, Phi = _all_modes(K, M)
    return lam[:k], Phi[:, :k]


@lowest_modes.defjvp
def _lowest_modes_jvp(k, primals, tangents):
    K, M = primals
    dK, dM = tangents
    lam, Phi = _all_modes(K, M)
    lk, Pk = lam[:k], Phi[:, :k]
    A = Phi.T @ (dK @ Pk)
    B = Phi.T @ (dM @ Pk)
    G = A - B * lk[None, :]
    dlam = jnp.diagonal(G[:k, :k])
    diff = lk[None, :] - lam[:, None]  # lambda_j - lambda_i, (n, k)
    sep = jnp.abs(diff) > _REPEATED * jnp.max(jnp.abs(lam))
    coef = jnp.where(sep, G / jnp.where(sep, diff, 1.0), 0.0)
    j = jnp.arange(k)
    coef = coef.at[j, j].set(-0.5 * B[j, j])
    return (lk, Pk), (dlam, Phi @ coef)


def mac(a, b):
    r"""Modal assurance criterion between the columns of a (p x k) and b (p x l):
    $|a_i^T b_j|^2 / (a_i^T a_i\, b_j^T b_j)$, a (k x l) matrix in [0, 1].

    (A private helper; a public `jaxvib.mac` is planned by the subspace identifier.)"""
    num = (a.T @ b) ** 2
    den = jnp.sum(a * a, axis=0)[:, None] * jnp.sum(b * b, axis=0)[None, :]
    return num / jnp.where(den > 0, den, 1.0)
