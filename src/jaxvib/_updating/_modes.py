"""Measured modal data at sensor DOFs: natural frequencies, real mode shapes, their errors."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._model import StructuralModel


class MeasuredModes(eqx.Module):
    r"""Measured modes: natural frequencies and real mode shapes at the sensor DOFs.

    **Fields:**

    - `omega`: (k,) natural frequencies (rad/s).
    - `shapes`: (p, k) real mode shapes at the sensors, one column per mode, any scaling.
    - `sensors`: the p model DOFs (0-based) the rows of `shapes` belong to.
    - `omega_std`: (k,) standard errors of omega (rad/s).
    - `shape_std`: (p, k) standard errors of the shape entries (in the units of `shapes`).

    The standard errors weight the residuals of [`jaxvib.update_model`][] and give its
    parameter uncertainties; for exact data pass any positive values (e.g. 1 % of the
    frequency and of the largest shape entry, as `from_model` does).
    """

    omega: Float[Array, " k"]
    shapes: Float[Array, "p k"]
    sensors: tuple[int, ...] = eqx.field(static=True)
    omega_std: Float[Array, " k"]
    shape_std: Float[Array, "p k"]

    def __init__(self, omega, shapes, sensors, omega_std=None, shape_std=None):
        omega = jnp.asarray(omega, dtype=jnp.float64)
        shapes = jnp.asarray(shapes, dtype=jnp.float64)
        if omega.ndim != 1:
            raise ValueError(f"`omega` must be 1-D (one frequency per mode), got {omega.shape}.")
        k = omega.shape[0]
        if shapes.ndim != 2 or shapes.shape[1] != k:
            raise ValueError(
                f"`shapes` must be (p, k) = (sensors, {k} modes), one column per mode; got "
                f"{shapes.shape}."
            )
        sensors = np.asarray(sensors)
        if sensors.shape != (shapes.shape[0],) or not np.issubdtype(sensors.dtype, np.integer):
            raise ValueError(
                f"`sensors` must be {shapes.shape[0]} integer DOF indices (one per row of "
                f"`shapes`), got {sensors!r}."
            )
        if len(set(sensors.tolist())) != sensors.size:
            raise ValueError(f"`sensors` must be distinct DOFs, got {sensors.tolist()}.")
        self.omega, self.shapes, self.sensors = omega, shapes, tuple(int(i) for i in sensors)
        self.omega_std = (
            0.01 * omega
            if omega_std is None
            else jnp.broadcast_to(jnp.asarray(omega_std, float), (k,))
        )
        default = 0.01 * jnp.max(jnp.abs(shapes), axis=0, keepdims=True)
        self.shape_std = jnp.broadcast_to(
            default if shape_std is None else jnp.asarray(shape_std, float), shapes.shape
        )

    @property
    def k(self) -> int:
        return self.omega.shape[0]

    @classmethod
    def from_model(
        cls,
        model: StructuralModel,
        sensors,
        modes,
        omega_rel_std=0.01,
        shape_rel_std=0.01,
        eigensolver=None,
    ):
        """Exact modes `modes` (0-based indices, ascending frequency) of `model`'s undamped
        problem at DOFs `sensors`, with standard errors `omega_rel_std` times omega and
        `shape_rel_std` times each shape's largest sensor entry. For tests, benchmarks and
        simulated measurements. `eigensolver`: as in `update_model` (default dense up to
        50 DOFs, subspace iteration above)."""
        from .update import default_eigensolver

        idx = np.asarray(modes)
        sensors = np.asarray(sensors)
        solver = default_eigensolver(model.n) if eigensolver is None else eigensolver
        lam, Phi = solver(model.K, model.M, int(idx.max()) + 1)
        omega = jnp.sqrt(jnp.clip(lam[idx], 0.0))
        shapes = Phi[sensors][:, idx]
        return cls(
            omega,
            shapes,
            sensors,
            omega_rel_std * omega,
            shape_rel_std * jnp.max(jnp.abs(shapes), axis=0, keepdims=True),
        )

    @classmethod
    def from_damped(cls, damped, sensors, omega_std=None, shape_std=None):
        """From identified damped modes ([`jaxvib.DampedModes`][], e.g. of
        `fit_damped_modes` or `era`): natural frequencies |lambda| and the complex shapes
        rotated to be as real as possible (each column divided by the phase of its largest
        entry; the real part kept)."""
        Z = damped.mode_shapes()
        big = jnp.take_along_axis(Z, jnp.argmax(jnp.abs(Z), axis=0)[None, :], axis=0)
        shapes = jnp.real(Z * jnp.conj(big) / jnp.abs(big))
        return cls(damped.natural_frequencies(), shapes, sensors, omega_std, shape_std)

    def noisy(self, key, omega_rel=0.01, shape_rel=0.01) -> "MeasuredModes":
        """A copy with Gaussian noise: omega (1 + omega_rel e), shapes + shape_rel times the
        largest entry of each shape times e; the standard errors are set to match."""
        import jax

        k1, k2 = jax.random.split(key)
        amp = shape_rel * jnp.max(jnp.abs(self.shapes), axis=0, keepdims=True)
        return MeasuredModes(
            self.omega * (1 + omega_rel * jax.random.normal(k1, self.omega.shape)),
            self.shapes + amp * jax.random.normal(k2, self.shapes.shape),
            self.sensors,
            omega_rel * self.omega,
            jnp.broadcast_to(amp, self.shapes.shape),
        )
