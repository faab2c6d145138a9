r"""Uncertainty of an identified model: parameter covariance and first-order standard errors.

Every identifier that can say how well its data determine its estimate fills
`Identification.uncertainty` with an [`jaxvib.Uncertainty`][]:

- the least-squares identifiers (`ConfigurationSpace`, `StateSpace`): the usual covariance
  $\hat\sigma_c^2 (Z^T W Z)^{-1}$ of each output column c of $ZP = U$, with
  $\hat\sigma_c^2 = \|r_c\|^2 / (m - p)$ from the residual (or the compensated normal
  equations' inverse with the given noise). It ignores the noise in the regressors, so it is
  flagged `biased=True` when the regressor columns are noisy (errors in variables): the
  estimate is then biased and the reported spread is only the variance part.
- output error (maximum likelihood): the inverse Fisher information at the estimate.

Derived quantities (matrix entries, eigenvalues, natural frequencies, damping ratios) get
standard errors by first-order propagation, $\mathrm{cov}(g) = J \Sigma J^T$ with
$J = \partial g/\partial\theta$ from `jax.jacfwd` (never finite differences).
"""

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

# Two-sided standard normal quantiles for the usual confidence levels (no scipy at run time).
_Z = {0.68: 0.994457883209753, 0.9: 1.6448536269514722, 0.95: 1.959963984540054,
      0.99: 2.5758293035489004}


class Uncertainty(eqx.Module):
    r"""Covariance of an identified parameter vector and standard errors of derived quantities.

    **Fields:**

    - `parameter_names`: one label per estimated parameter, in the order of `covariance`
      (e.g. `"K[2,3]"`, `"MinvC[1,1]"`, `"D1[3,1]"`).
    - `covariance`: (p, p) covariance of the parameter vector (first order).
    - `std`: quantity name -> standard errors with the quantity's own shape: matrix entries
      (`"M"`, `"C"`, `"K"` or `"MinvK"`, `"MinvC"`, `"D1"`), `"eigenvalues"` (complex: the
      real part is the standard error of Re(lambda), the imaginary part that of
      Im(lambda)), `"natural_frequencies"` (rad/s), `"damping_ratios"`.
    - `biased`: True when the estimator is biased under the data's noise (least squares with
      noisy regressors): the standard errors then describe the spread, not the error.
    - `noise_variance`: the noise variance used (per output column for least squares, per
      channel for output error).
    - `dof`: residual degrees of freedom (samples minus parameters), used for the variance
      estimate.
    """

    parameter_names: tuple[str, ...] = eqx.field(static=True)
    covariance: Float[Array, "p p"]
    std: dict[str, Array]
    biased: bool = eqx.field(static=True, default=False)
    noise_variance: Any = None
    dof: Any = None

    def interval(self, name: str, value, level: float = 0.95):
        r"""Normal-approximation confidence interval `(low, high)` of quantity `name` around
        its estimate `value`: $value \pm z_{(1+level)/2}\,\mathrm{std}$.

        For complex eigenvalues the real and imaginary parts get their own intervals.
        `level` is one of 0.68, 0.9, 0.95, 0.99."""
        if level not in _Z:
            raise ValueError(f"`level` must be one of {sorted(_Z)}, got {level!r}.")
        if name not in self.std:
            raise KeyError(f"No standard error for {name!r}; available: {sorted(self.std)}.")
        z = _Z[level]
        s = self.std[name]
        value = jnp.asarray(value)
        if jnp.iscomplexobj(value):
            half = z * (s.real + 1j * s.imag)
            return value - half, value + half
        return value - z * s, value + z * s


def propagate(fun: Callable, theta: Float[Array, " p"], covariance: Float[Array, "p p"]):
    r"""First-order standard errors of `fun(theta)` (any pytree of real or complex arrays):
    $\sqrt{\mathrm{diag}(J \Sigma J^T)}$ with $J$ from `jax.jacfwd`. A complex output gets a
    complex standard error: std of the real part + 1j * std of the imaginary part."""

    def one(J):
        J = J.reshape(-1, theta.shape[0])
        if jnp.iscomplexobj(J):
            re = _diag_quad(J.real, covariance)
            im = _diag_quad(J.imag, covariance)
            return re + 1j * im
        return _diag_quad(J, covariance)

    out = fun(theta)
    jac = jax.jacfwd(fun)(theta)
    return jax.tree_util.tree_map(lambda o, J: one(J).reshape(jnp.shape(o)), out, jac)


def _diag_quad(J, S):
    return jnp.sqrt(jnp.clip(jnp.einsum("ip,pq,iq->i", J, S, J), 0.0))


def modal_std(model_of: Callable, theta, covariance) -> dict[str, Array]:
    """Standard errors of the eigenvalues, natural frequencies and damping ratios of the
    model `model_of(theta)`, by first-order propagation."""

    def modal(t):
        mdl = model_of(t)
        lam = mdl.eigenvalues()
        return {
            "eigenvalues": lam,
            "natural_frequencies": mdl.natural_frequencies(),
            "damping_ratios": -lam.real / jnp.abs(lam),
        }

    return propagate(modal, theta, covariance)
