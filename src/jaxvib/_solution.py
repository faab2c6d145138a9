"""Result codes and the result type shared by every identifier."""

import warnings
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ._model import AbstractModel


class RESULTS(optx.RESULTS):  # pyright: ignore[reportGeneralTypeIssues]
    """Result codes of jaxvib, extending `optimistix.RESULTS`.

    `successful` means the estimate is trustworthy in the sense checked by the identifier;
    every other item names a numerical failure. Inside `jax.vmap` with `throw=False` a failed
    trial carries its code instead of raising.
    """

    rank_deficient = (
        "The least-squares regressor is rank deficient: the data do not determine every "
        "unknown. Add independent excitations or excite every DOF (ConfigurationSpace: "
        "or give `known_mass`)."
    )
    not_enough_samples = "Fewer samples (rows) than unknowns: lengthen the record or sample faster."
    dependent_excitations = (
        "The force channels are linearly dependent (the same waveform on several "
        "channels): use independent waveforms or phases for each force."
    )
    series_not_converged = (
        "The orthogonal-polynomial series does not represent the measured signal "
        "(expansion residual above tolerance): use a smooth excitation or a higher degree."
    )
    fit_not_converged = (
        "The iterative fit did not converge (a failure of the fit from its start, not of "
        "the data): give a better initial guess, more steps, or use Levenberg-Marquardt."
    )
    nonfinite_data = "The data contain NaN or inf."
    no_modes = (
        "No modal content found: the Hankel singular values show no drop between a signal "
        "and a noise subspace (white noise, or a signal that is zero). Check the channel and "
        "the trigger of the free response, or pass `order=` if you know it."
    )
    spurious_modes = (
        "Some fitted modes do not belong to the signal: they contribute almost nothing "
        "(below 1e-6 of the data) or decay within one sample. Fit fewer modes (`n_modes`)."
    )
    invalid_data = (
        "The data or settings break a value requirement that could only be checked inside "
        "jit/vmap: stacked records with different B, sample times not strictly increasing, "
        "non-positive frequencies, negative weights, or a known_mass that is not symmetric "
        "positive definite. Call identify outside the transform for a message naming it."
    )
    realization_failed = (
        "ERA's realization has non-finite poles: the Hankel matrix has fewer significant "
        "singular values than the order asks for. Lower `order` or lengthen the record."
    )
    modes_not_independent = (
        "The measured modal matrix is singular or ill-conditioned: the free response does "
        "not show every mode independently. Start it from an impulse or initial state that "
        "moves every mode, and measure every DOF."
    )
    mode_not_forced = (
        "A mode does not respond to the forced excitation, so its modal mass (scale) is "
        "undetermined: force it at another location or with other frequency content."
    )
    poorly_determined = (
        "Some directions of the regressor are at the noise floor: the noise in the data is "
        "as large as their signal, so the data do not determine every unknown (a rank "
        "deficiency hidden by noise). Add independent excitations, excite every DOF, give "
        "`known_mass`, or reduce the noise."
    )
    inconsistent_fit = (
        "The model does not explain the data: the residual is far above what the noise "
        "explains, or it is not white (structure the model misses). Check the channels "
        "(swapped, shifted or mislabelled signals), the model structure (e.g. "
        "`symmetric=True` on a non-symmetric system) and the stated noise level; the "
        "thresholds are set with `checks=jaxvib.FitChecks(...)`."
    )
    noise_dominated = (
        "After removing the stated noise's contribution the normal equations are not "
        "positive definite: in some direction the stated noise exceeds what the data "
        "contain. The noise level is overstated, or that direction is not excited."
    )


class IdentificationError(ValueError):
    """Raised by `identify(..., throw=True)` when the problem cannot be identified.

    The message says why and what to change.
    """


_MODEL_FIELDS = ("M", "C", "K", "B")


class Identification(eqx.Module):
    """The result of [`jaxvib.identify`][] (and of [`jaxvib.berman_update`][]).

    **Fields:**

    - `model`: the identified model (a `StructuralModel` for configuration-space
      identification, a `StateSpaceModel` for state-space identification).
    - `result`: a [`jaxvib.RESULTS`][] code.
    - `stats`: diagnostics: `residual_norm`, `rank`, `unknowns` (columns of the regressor),
      `condition_number`, `n_samples` and identifier-specific entries.
    - `initial_conditions`: `(x0, v0)` where the identifier estimates them (Chebyshev,
      OutputError), else `None`.
    - `uncertainty`: standard errors and covariances where the identifier provides them
      (a [`jaxvib.Uncertainty`][] for OutputError and the least-squares identifiers), else `None`.
    """

    model: AbstractModel
    result: RESULTS
    stats: dict[str, Any]
    initial_conditions: Any = None
    uncertainty: Any = None

    def __getattr__(self, name):
        # `berman_update` returned a bare StructuralModel before: `upd.M` keeps working
        # for one release (deprecated; use `upd.model.M`).
        if name in _MODEL_FIELDS:
            warnings.warn(
                f"Accessing `.{name}` on a solution is deprecated; use `.model.{name}`.",
                DeprecationWarning,
                stacklevel=2,
            )
            return getattr(self.model, name)
        raise AttributeError(name)


def failure(result: RESULTS) -> RESULTS:
    """The first failing element of a concrete (possibly batched) result, as a scalar
    item; `RESULTS.successful` when every element succeeded."""
    ok = np.atleast_1d(np.asarray(result == RESULTS.successful))
    if ok.all():
        return RESULTS.successful
    i = int(np.flatnonzero(~ok.ravel())[0])
    return jax.tree_util.tree_map(lambda v: jnp.ravel(jnp.asarray(v))[i], result)


def message(result: RESULTS) -> str:
    """The message of `failure(result)` (concrete results only)."""
    return RESULTS[failure(result)]


def code(result: RESULTS) -> jax.Array:
    """The integer code of a result (0 = successful), for per-trial arrays such as
    `MonteCarloResult.result`. The one place that reads the enumeration's integer."""
    return result._value


def code_names() -> dict[int, str]:
    """{integer code: item name} of every RESULTS item (for summaries of codes)."""
    return {int(code(item)): name for name, item in RESULTS._name_to_item.items()}


def raise_if_failed(solution, who: str, hint: str = ""):
    """The `throw=True` behaviour of a solution with a `result`: outside transforms raise
    `IdentificationError` ("who: message hint"); under jit an equinox runtime error."""
    result = solution.result
    if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(result)):
        return error_if_failed(solution, result)
    if not bool(np.all(np.asarray(result == RESULTS.successful))):
        raise IdentificationError(f"{who}: {message(result)}" + (f" {hint}" if hint else ""))
    return solution


def error_if_failed(x, result: RESULTS):
    """Raise the message of `result` at run time (jit-safe) unless it is successful."""
    return result.error_if(x, result != RESULTS.successful)
