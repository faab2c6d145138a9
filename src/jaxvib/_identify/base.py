import abc

import equinox as eqx
import numpy as np

from .._solution import RESULTS, Identification, IdentificationError, error_if_failed, is_concrete


class AbstractIdentifier(eqx.Module):
    """An identification method: holds settings only; the data go to [`jaxvib.identify`][].

    Subclasses implement `fit(data) -> Identification` (pure JAX, jit- and vmap-able, no
    raising on numerical failure: a result code instead) and may refine `explain` to say,
    on concrete data, why a failed problem failed and what to change.
    """

    @abc.abstractmethod
    def fit(self, data) -> Identification:
        """Identify from `data`; numerical failure is reported in `result`."""

    def explain(self, data, solution: Identification) -> str:
        """Human-readable reason for a failed `solution` (called outside transforms)."""
        return describe_failure(solution, labels=None, who=type(self).__name__)


def identify(data, identifier: AbstractIdentifier, *, throw: bool = True) -> Identification:
    r"""Identify a structural model from measured data.

    **Arguments:**

    - `data`: a [`jaxvib.TimeRecord`][], a [`jaxvib.SteadyStateRecord`][], or a sequence of
      records stacked into one regression (the paper's "independent set" of excitations);
      for `FreeForced`, the pair `(free_record, forced_record)`.
    - `identifier`: e.g. `ConfigurationSpace()`, `StateSpace()`, `Chebyshev()`.
    - `throw`: raise `jaxvib.IdentificationError` (outside jit, with an explanation naming
      the DOFs or channels at fault) or an equinox runtime error (inside jit) when the
      problem is not identifiable. With `throw=False` the result carries the code, so a
      failed trial inside `jax.vmap` is a data point, not a crash.

    **Returns:** a [`jaxvib.Identification`][] with `model`, `result` and `stats`.

    **Example:**

    ```python
    sol = jaxvib.identify(record, jaxvib.ConfigurationSpace())
    sol.model.M, sol.stats["condition_number"]
    ```
    """
    if not isinstance(identifier, AbstractIdentifier):
        raise TypeError(
            "`identifier` must be a jaxvib identifier such as ConfigurationSpace() or "
            f"StateSpace(), got {type(identifier).__name__}."
        )
    sol = eqx.filter_jit(_fit)(data, identifier)
    if throw:
        if is_concrete(sol.result._value):
            if not bool(np.all(np.asarray(sol.result._value) == RESULTS.successful._value)):
                raise IdentificationError(identifier.explain(data, sol))
        else:
            sol = error_if_failed(sol, sol.result)
    return sol


def _fit(data, identifier):
    return identifier.fit(data)


def describe_failure(solution: Identification, labels, who: str, hints: list[str] | None = None):
    """Explain a least-squares failure from the stats, naming the DOFs/unknowns involved."""
    code = int(np.max(np.asarray(solution.result._value)))
    base = RESULTS._index_to_message[code]
    st = {k: np.asarray(v) for k, v in solution.stats.items()}
    lines = [f"{who}: {base}"]
    if "rank" in st and "unknowns" in st:
        lines.append(
            f"The regressor has rank {int(st['rank'])} < {int(st['unknowns'])} unknowns "
            f"(condition number {float(st['condition_number']):.3g}, "
            f"{int(st['n_samples'])} samples)."
        )
    for h in hints or []:
        lines.append(h)
    return " ".join(lines)
