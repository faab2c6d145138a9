"""Result codes and the result type shared by every identifier."""

from typing import Any

import equinox as eqx
import equinox.internal as eqxi
import jax
import optimistix as optx


class RESULTS(optx.RESULTS):  # pyright: ignore[reportGeneralTypeIssues]
    """Result codes of jaxvib, extending `optimistix.RESULTS`.

    `successful` means the estimate is trustworthy in the sense checked by the identifier;
    every other item names a numerical failure. Inside `jax.vmap` with `throw=False` a failed
    trial carries its code instead of raising.
    """

    rank_deficient = (
        "The least-squares regressor is rank deficient: the data do not determine every "
        "unknown. Add independent excitations, excite every DOF, or give `known_mass`."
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
        "The modal fit did not converge: give a better initial guess, more steps, or "
        "use Levenberg-Marquardt."
    )
    nonfinite_data = "The data contain NaN or inf."


class IdentificationError(ValueError):
    """Raised by `identify(..., throw=True)` when the problem cannot be identified.

    The message says why and what to change.
    """


class Identification(eqx.Module):
    """The result of [`jaxvib.identify`][].

    **Fields:**

    - `model`: the identified model (a `StructuralModel` for configuration-space
      identification, a `StateSpaceModel` for state-space identification).
    - `result`: a [`jaxvib.RESULTS`][] code.
    - `stats`: diagnostics: `residual_norm`, `rank`, `unknowns` (columns of the regressor),
      `condition_number`, `n_samples` and identifier-specific entries.
    - `initial_conditions`: `(x0, v0)` where the identifier estimates them (Chebyshev),
      else `None`.
    - `uncertainty`: a [`jaxvib.Uncertainty`][] (parameter covariance, standard errors of
      matrix entries, eigenvalues, natural frequencies and damping ratios) where the
      identifier provides one, else `None`.
    """

    model: Any
    result: RESULTS
    stats: dict[str, Any]
    initial_conditions: Any = None
    uncertainty: Any = None


def is_concrete(*xs) -> bool:
    """True when none of the leaves of `xs` is a JAX tracer (we are not under a transform)."""
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(xs))


def error_if_failed(x, result: RESULTS):
    """Raise the message of `result` at run time (jit-safe) unless it is successful."""
    return eqxi.branched_error_if(
        x, result != RESULTS.successful, result._value, RESULTS._index_to_message
    )
