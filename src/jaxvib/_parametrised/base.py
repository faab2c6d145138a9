"""The parametrised-model family: M(theta), C(theta), K(theta) from element parameters."""

import abc
import copy

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._model import StructuralModel


class AbstractParametrisedModel(eqx.Module):
    r"""A structure whose matrices are functions of named physical parameters theta.

    $M(\theta)$, $C(\theta)$, $K(\theta)$ are assembled from element matrices; every
    method is pure JAX, so `model(theta)` can be jitted, vmapped and differentiated in
    theta. Concrete subclasses are final and declare:

    - `names`: tuple of parameter names, e.g. `("k1", ..., "m1", ..., "c1", ...)`.
    - `theta`: the nominal values (float64, one per name).
    - `free`: tuple of bools, which parameters an estimator may change (the others stay at
      their nominal value).
    - `positive`: tuple of bools, which parameters are kept positive by the log transform
      (`to_unconstrained` / `from_unconstrained`); parameters with nominal value 0 (an
      absent dashpot) cannot be log-transformed and use the identity.
    - `B`: the n x r force distribution matrix of the assembled `StructuralModel`.
    - `matrices(theta) -> (M, C, K)`: the assembly.
    """

    names: eqx.AbstractVar[tuple[str, ...]]
    theta: eqx.AbstractVar[Float[Array, " q"]]
    free: eqx.AbstractVar[tuple[bool, ...]]
    positive: eqx.AbstractVar[tuple[bool, ...]]
    B: eqx.AbstractVar[Float[Array, "n r"]]

    @abc.abstractmethod
    def matrices(self, theta: Float[Array, " q"]) -> tuple[Array, Array, Array]:
        """(M, C, K) at the parameter vector `theta` (all q parameters)."""

    # --- concrete helpers shared by every member ------------------------------------
    @property
    def n(self) -> int:
        """Number of DOFs."""
        return self.B.shape[0]

    def model(self, theta: Float[Array, " q"] | None = None) -> StructuralModel:
        """The [`jaxvib.StructuralModel`][] at `theta` (default: the nominal values).

        Differentiable in theta; the value checks of `StructuralModel` run only on
        concrete inputs (an invalid concrete theta, e.g. a negative mass, raises)."""
        theta = self.theta if theta is None else self._full_theta(theta, "theta")
        M, C, K = self.matrices(theta)
        return StructuralModel(M=M, C=C, K=K, B=self.B)

    def _full_theta(self, theta, name: str):
        theta = jnp.asarray(theta, dtype=jnp.float64)
        if theta.shape[-1:] != (len(self.names),):
            raise ValueError(
                f"`{name}` must hold all {len(self.names)} parameters {self.names}, got "
                f"shape {theta.shape}; use `expand(theta_free)` for the free ones only."
            )
        return theta

    def index(self, name: str) -> int:
        """Position of parameter `name` in `names` (ValueError listing the names if absent)."""
        try:
            return self.names.index(name)
        except ValueError:
            raise ValueError(f"No parameter {name!r}; the parameters are {self.names}.") from None

    @property
    def free_index(self) -> np.ndarray:
        """Indices of the free parameters in `names`."""
        return np.flatnonzero(np.asarray(self.free, dtype=bool))

    @property
    def free_names(self) -> tuple[str, ...]:
        return tuple(self.names[i] for i in self.free_index)

    def expand(self, theta_free: Float[Array, " f"]) -> Float[Array, " q"]:
        """The full parameter vector: the nominal values with the free ones replaced."""
        return self.theta.at[self.free_index].set(jnp.asarray(theta_free, dtype=jnp.float64))

    def restrict(self, theta: Float[Array, " q"]) -> Float[Array, " f"]:
        """The free entries of a full parameter vector."""
        return jnp.asarray(theta)[..., self.free_index]

    def to_unconstrained(self, theta_free: Float[Array, " f"]) -> Float[Array, " f"]:
        """z = log(theta / theta_nominal) for positive parameters, theta - nominal otherwise."""
        pos, nom = self._transform_parts()
        theta_free = jnp.asarray(theta_free, dtype=jnp.float64)
        safe = jnp.where(pos, theta_free, 1.0)
        return jnp.where(pos, jnp.log(safe / jnp.where(pos, nom, 1.0)), theta_free - nom)

    def from_unconstrained(self, z: Float[Array, " f"]) -> Float[Array, " f"]:
        """Inverse of `to_unconstrained`: positive parameters stay positive for every z."""
        pos, nom = self._transform_parts()
        return jnp.where(pos, nom * jnp.exp(jnp.where(pos, z, 0.0)), z + nom)

    def _transform_parts(self):
        idx = self.free_index
        pos = jnp.asarray(np.asarray(self.positive, dtype=bool)[idx])
        return pos, self.theta[idx]

    def with_free(self, names) -> "AbstractParametrisedModel":
        """A copy in which exactly the parameters `names` are free (the rest fixed)."""
        names = (names,) if isinstance(names, str) else tuple(names)
        idx = {self.index(nm) for nm in names}
        new = copy.copy(self)
        # `free` is a static field (it fixes array shapes), so not reachable by tree_at.
        object.__setattr__(new, "free", tuple(i in idx for i in range(len(self.names))))
        return new

    def with_theta(self, theta) -> "AbstractParametrisedModel":
        """A copy with nominal values `theta` (all q of them), e.g. a damaged state."""
        return eqx.tree_at(lambda s: s.theta, self, self._full_theta(theta, "theta"))

    def scaled(self, factors: dict[str, float]) -> "AbstractParametrisedModel":
        """A copy with some nominal values multiplied, e.g. `scaled({"k3": 0.85})`
        (15 % stiffness loss in element 3)."""
        theta = self.theta
        for nm, f in factors.items():
            theta = theta.at[self.index(nm)].multiply(f)
        return self.with_theta(theta)
