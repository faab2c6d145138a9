"""The samples a modal fit works on: times from the record's start, one quantity, weights."""

import jax.numpy as jnp
import numpy as np

from .._checks import concrete
from .._record import TimeRecord


def free_response(record: TimeRecord, quantity: str | None, who: str):
    """(tau, X, w): times from the first sample, the (m, p) channels and row weights."""
    if not isinstance(record, TimeRecord):
        raise TypeError(f"{who} needs a jaxvib.TimeRecord, got {type(record).__name__}.")
    if quantity is None:
        quantity = next(q for q in ("x", "v", "a") if getattr(record, q) is not None)
    if quantity not in ("x", "v", "a"):
        raise ValueError(f"`quantity` must be 'x', 'v' or 'a', got {quantity!r}.")
    record.require(quantity, who=who)
    X = getattr(record, quantity)
    if concrete(X) and not np.any(np.asarray(X)):
        raise ValueError(
            f"{who}: `{quantity}` is identically zero, so there are no modes to find; record "
            "a free response after a non-zero initial condition or an impulse, or choose "
            "another `quantity`."
        )
    w = jnp.ones(record.m) if record.weights is None else record.weights
    return record.t - record.t[0], X, w
