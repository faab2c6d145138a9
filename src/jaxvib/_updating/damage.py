"""Damage localisation: the change of each element parameter between a reference and a
damaged state, with its confidence interval, and the elements flagged."""

import statistics
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .._parametrised.base import AbstractParametrisedModel
from .._solution import RESULTS
from ._modes import MeasuredModes
from .update import ModelUpdate, _without_damping, update_model


class DamageLocalisation(eqx.Module):
    """The result of [`jaxvib.localise_damage`][].

    **Fields** (arrays over the free M/K parameters, named by `names`):

    - `names`: the parameter names.
    - `reference_value`: the reference estimates.
    - `change`: damaged minus reference estimate.
    - `relative_change`: `change` divided by the reference estimate (-0.15 = 15 % loss).
    - `std`: standard error of `change`, sqrt(std_ref^2 + std_damaged^2) (the two
      measurement campaigns are independent).
    - `lower`, `upper`: the two-sided confidence interval at `level`.
    - `flagged`: True where the interval excludes zero (the change is significant).
    - `reference`, `damaged`: the two [`jaxvib.ModelUpdate`][]s.
    - `result`: successful only if both updates are.
    - `stats`: `level`, `z` (the normal quantile used).
    """

    names: tuple[str, ...] = eqx.field(static=True)
    reference_value: Float[Array, " f"]
    change: Float[Array, " f"]
    relative_change: Float[Array, " f"]
    std: Float[Array, " f"]
    lower: Float[Array, " f"]
    upper: Float[Array, " f"]
    flagged: Bool[Array, " f"]
    reference: ModelUpdate
    damaged: ModelUpdate
    result: RESULTS
    stats: dict[str, Any]

    def report(self) -> str:
        """A table of the parameters, their changes and confidence intervals (concrete)."""
        lines = [f"{'parameter':<10} {'change %':>9} {'interval %':>20}  flagged"]
        ref = np.asarray(self.reference_value)
        for i, nm in enumerate(self.names):
            lo, hi = (100 * float(np.asarray(b)[i] / ref[i]) for b in (self.lower, self.upper))
            rc = 100 * float(self.relative_change[i])
            mark = "  <--" if bool(self.flagged[i]) else ""
            lines.append(f"{nm:<10} {rc:9.2f} [{lo:8.2f}, {hi:8.2f}]{mark}")
        return "\n".join(lines)


def localise_damage(
    parametrised: AbstractParametrisedModel,
    reference: MeasuredModes,
    damaged: MeasuredModes,
    *,
    level: float = 0.99,
    regularisation: float | Array = 0.0,
    max_steps: int = 100,
    throw: bool = True,
) -> DamageLocalisation:
    r"""Locate damage: update the free parameters of `parametrised` to the reference modes
    and, separately, to the damaged modes; flag a parameter when its change is significant.

    With $\hat\theta_r \pm \sigma_r$ and $\hat\theta_d \pm \sigma_d$ from
    [`jaxvib.update_model`][] (standard errors propagated from the modal data's),
    $\Delta = \hat\theta_d - \hat\theta_r$ has standard error
    $\sigma = \sqrt{\sigma_r^2 + \sigma_d^2}$; parameter i is flagged when
    $|\Delta_i| > z\,\sigma_i$, $z = \Phi^{-1}((1 + \text{level})/2)$: a two-sided test at
    `level` (default 0.99, so an unchanged parameter is flagged in about 1 % of campaigns).

    **Arguments:** `parametrised` (prior model, free mask: the candidate elements),
    `reference`, `damaged` ([`jaxvib.MeasuredModes`][] of the two states, same sensors),
    `level`, `regularisation`, `max_steps`, `throw` (as `update_model`). Jit- and
    vmap-able with `throw=False` (Monte Carlo over noisy campaigns).

    **Returns:** a [`jaxvib.DamageLocalisation`][].
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"`level` must lie in (0, 1), e.g. 0.99; got {level!r}.")
    if tuple(reference.sensors) != tuple(damaged.sensors):
        raise ValueError(
            "`reference` and `damaged` must be measured at the same sensors, got "
            f"{reference.sensors} and {damaged.sensors}."
        )
    ref = update_model(
        parametrised, reference, regularisation=regularisation, max_steps=max_steps, throw=throw
    )
    dam = update_model(
        parametrised, damaged, regularisation=regularisation, max_steps=max_steps, throw=throw
    )
    pm = _without_damping(parametrised)
    idx = pm.free_index
    tr, td = ref.theta[idx], dam.theta[idx]
    change = td - tr
    std = jnp.sqrt(ref.theta_std[idx] ** 2 + dam.theta_std[idx] ** 2)
    z = statistics.NormalDist().inv_cdf((1.0 + level) / 2.0)
    result = RESULTS.where(ref.result == RESULTS.successful, dam.result, ref.result)
    return DamageLocalisation(
        names=pm.free_names,
        reference_value=tr,
        change=change,
        relative_change=change / tr,
        std=std,
        lower=change - z * std,
        upper=change + z * std,
        flagged=jnp.abs(change) > z * std,
        reference=ref,
        damaged=dam,
        result=result,
        stats={"level": jnp.asarray(level), "z": jnp.asarray(z)},
    )
