import abc

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float


class AbstractExcitation(eqx.Module):
    """A force history f(t) with r channels; the structure feels B f(t).

    Subclasses implement `__call__(t)` (the r channel values at time t, differentiable in
    the excitation's parameters). They may add initial conditions (an impulse) through
    `initial_velocity`, and declare discontinuities through `jump_times`, so that the ODE
    solver steps onto them.
    """

    @abc.abstractmethod
    def __call__(self, t: Float[Array, ""]) -> Float[Array, " r"]:
        """Force channel values at time t."""

    @property
    @abc.abstractmethod
    def r(self) -> int:
        """Number of force channels."""

    def sample(self, ts: Float[Array, " m"]) -> Float[Array, "m r"]:
        """Sampled values f(t_j), shape (m, r)."""
        return _sample(self, jnp.asarray(ts, dtype=jnp.float64))

    def jump_times(self, t0: float, t1: float) -> Float[Array, " j"] | None:
        """Times where f is discontinuous, covering [t0, t1] (some may lie outside; the
        solver ignores those). None: f is smooth."""
        return None

    def initial_velocity_impulse(self) -> Float[Array, " r"] | None:
        """Impulse (N s) per channel applied at t0 (None: no impulse)."""
        return None


@eqx.filter_jit
def _sample(excitation, ts):
    # Compiled once per excitation type and shape: op-by-op vmap would compile every
    # primitive separately on each new shape.
    return jax.vmap(excitation)(ts)
