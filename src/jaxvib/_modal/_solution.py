"""The result types of the modal fitters: damped modes and a fit solution."""

import warnings
from typing import Any

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Complex, Float

from .._solution import RESULTS


class DampedModes(eqx.Module):
    r"""Damped modal parameters of Eq. (58),
    $x(t) = 2\sum_i e^{-\alpha_i t}(C_i\cos\omega_i t - S_i\sin\omega_i t)$.

    **Fields:**

    - `alpha`: (k,) damping factors alpha_i (1/s), lambda_i = -alpha_i + j omega_i.
    - `omega`: (k,) damped frequencies omega_i (rad/s), ascending.
    - `C`, `S`: (p, k) real and imaginary parts of the complex amplitudes a_i = C_i + j S_i
      (Eq. 57), one column per mode, one row per channel; time is measured from the first
      sample of the fitted record. `None` when only the eigenvalues are known (an initial
      guess).
    """

    alpha: Float[Array, " k"]
    omega: Float[Array, " k"]
    C: Float[Array, "p k"] | None = None
    S: Float[Array, "p k"] | None = None

    @property
    def k(self) -> int:
        """Number of modes."""
        return self.omega.shape[-1]

    def eigenvalues(self) -> Complex[Array, " 2k"]:
        """The 2k eigenvalues -alpha_i -+ j omega_i, as models report them
        (`AbstractModel.eigenvalues`): ascending damped frequency, conjugates adjacent
        (negative imaginary part first). `eigenvalues()[1::2]` is one per pair."""
        lam = self._upper()
        both = jnp.stack([jnp.conj(lam), lam], axis=-1)
        return both.reshape(*lam.shape[:-1], 2 * lam.shape[-1])

    def _upper(self) -> Complex[Array, " k"]:
        # lambda_i = -alpha_i + j omega_i: the pole of Eq. (57) of each mode.
        return -self.alpha + 1j * self.omega

    def damping_ratios(self) -> Float[Array, " 2k"]:
        """Damping ratios zeta = -Re(lambda)/|lambda| in the order of `eigenvalues()` (2k,
        each mode's twice), as models report them; `damping_ratios()[1::2]` is one per
        mode."""
        lam = self.eigenvalues()
        return -lam.real / jnp.abs(lam)

    @property
    def zeta(self) -> Float[Array, " k"]:
        """Deprecated: one ratio per mode; use `damping_ratios()[1::2]`."""
        warnings.warn(
            "DampedModes.zeta is deprecated; use DampedModes.damping_ratios()[1::2].",
            DeprecationWarning,
            stacklevel=2,
        )
        return self.alpha / jnp.sqrt(self.alpha**2 + self.omega**2)

    def natural_frequencies(self) -> Float[Array, " k"]:
        """Undamped natural frequencies |lambda_i| (rad/s)."""
        return jnp.sqrt(self.alpha**2 + self.omega**2)

    def mode_shapes(self) -> Complex[Array, "p k"]:
        """Complex amplitudes a_i = C_i + j S_i (columns): the measured, unscaled complex
        mode shapes of Eq. (56)'s upper half."""
        if self.C is None or self.S is None:
            raise ValueError("These modes carry no amplitudes (C, S); fit them first.")
        return self.C + 1j * self.S

    def response(self, t: Float[Array, " m"]) -> Float[Array, "m p"]:
        """Eq. (58) evaluated at times `t` (measured from the fitted record's start)."""
        return 2 * jnp.real(jnp.exp(t[:, None] * self._upper()[None, :]) @ self.mode_shapes().T)


_MODES_ATTRIBUTES = (
    "alpha",
    "omega",
    "C",
    "S",
    "k",
    "eigenvalues",
    "damping_ratios",
    "natural_frequencies",
    "mode_shapes",
    "response",
)


class ModalFit(eqx.Module):
    """The result of [`jaxvib.fit_damped_modes`][], [`jaxvib.era`][] and
    [`jaxvib.spectral_peaks`][], shaped like `optimistix.Solution`.

    **Fields:**

    - `value`: the [`jaxvib.DampedModes`][].
    - `result`: a [`jaxvib.RESULTS`][] code (`fit_not_converged` when Gauss-Newton did not
      converge, or converged onto a degenerate basis).
    - `stats`: `iterations`, `residual_norm` (relative, ||x - fit|| / ||x||), and
      method-specific entries (ERA: `singular_values`, `order`, `stable`).

    Every modal result has `result` and `stats` (and `value`), like
    [`jaxvib.Identification`][] (`model`).
    """

    value: DampedModes
    result: RESULTS
    stats: dict[str, Any]

    def __getattr__(self, name):
        # `spectral_peaks` returned bare DampedModes before: `peaks.omega` keeps working
        # for one release (deprecated; use `peaks.value.omega`).
        if name in _MODES_ATTRIBUTES:
            warnings.warn(
                f"Accessing `.{name}` on a ModalFit is deprecated; use `.value.{name}`.",
                DeprecationWarning,
                stacklevel=2,
            )
            return getattr(self.value, name)
        raise AttributeError(name)
