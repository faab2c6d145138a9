"""The modal basis of Eq. (58) and the variable-projection least squares on it, shared by
the damped-modal fit (`fit.py`) and ERA's amplitude step (`era.py`)."""

import jax.numpy as jnp
from jaxtyping import Array, Float

from .. import _linalg


def basis(tau: Float[Array, " m"], alpha, omega) -> Float[Array, "m 2k"]:
    """The columns of Eq. (58): 2 e^{-alpha tau} cos(omega tau), -2 e^{-alpha tau} sin(omega tau)."""
    env = 2 * jnp.exp(-tau[:, None] * alpha[None, :])
    ph = tau[:, None] * omega[None, :]
    return jnp.concatenate([env * jnp.cos(ph), -env * jnp.sin(ph)], axis=1)


def project(tau, X, sw, alpha, omega):
    # Variable projection: for fixed (alpha, omega) the amplitudes C, S are a linear
    # least-squares problem, solved by Householder QR of the column-normalised basis.
    Phi = basis(tau, alpha, omega) * sw[:, None]
    norms = jnp.linalg.norm(Phi, axis=0)
    norms = jnp.where(norms > 0, norms, 1.0)
    Q, R = _linalg.qr(Phi / norms[None, :])
    Xw = X * sw[:, None]
    QtX = Q.T @ Xw
    return Q, R, norms, QtX, Xw


def amplitudes(tau, X, w, alpha, omega):
    """Least-squares C, S (each p x k) of Eq. (58) for given alpha, omega, and the basis
    pivot ratio (smallest / largest |diag R| of the column-normalised QR)."""
    sw = jnp.sqrt(w)
    Q, R, norms, QtX, Xw = project(tau, X, sw, alpha, omega)
    coef = _linalg.solve_upper(R, QtX) / norms[:, None]
    k = omega.shape[0]
    d = jnp.abs(jnp.diag(R))
    return coef[:k].T, coef[k:].T, jnp.min(d) / jnp.max(d)
