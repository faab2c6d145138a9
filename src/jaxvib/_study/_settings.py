"""The settings of a Monte Carlo study (`Study`); their preparation is `_prepare.py`."""

import equinox as eqx
import jax

from .._checks import as_float, check_times
from .._excitation import AbstractExcitation
from .._identify import AbstractIdentifier
from .._model import StructuralModel
from .._simulate import AbstractSimulator, Diffrax


class Study(eqx.Module):
    r"""Settings of a Monte Carlo noise study: what is simulated, how it is measured and how
    it is identified. Run it with [`jaxvib.monte_carlo`][] (one setting) or
    [`jaxvib.sweep`][] (a grid of noise levels, sampling intervals, record lengths and
    excitations in one call).

    The noise-free response is simulated once per excitation; only the noise changes from
    trial to trial.

    **Arguments:**

    - `model`: the true [`jaxvib.StructuralModel`][].
    - `excitation`: an excitation, or a tuple of excitations whose records are stacked into
      one regression (the paper's independent set of tests).
    - `ts`: (m,) sample times of the base grid. Sweeps over sampling intervals keep every
      k-th sample of this grid, and sweeps over record lengths its first samples, through
      0/1 record weights, so all grid points share one shape (and one compilation).
    - `noise`: a [`jaxvib.GaussianNoise`][], or any equinox Module called as
      `noise(record, *, key) -> record` (sensor dropouts, coloured noise, ...).
    - `identifier`: e.g. `ConfigurationSpace()`, `StateSpace()`,
      `ConfigurationSpace(symmetric=True)`.
    - `simulator`: how the noise-free record is simulated (default `Diffrax()`;
      `ZeroOrderHold()` is exact and fast for piecewise-constant forcing on a uniform grid).

    **Example:**

    ```python
    study = jaxvib.Study(model=jaxvib.systems.spring_mass_chain(), excitation=exc,
                         ts=jnp.linspace(0, 200, 2001), noise=jaxvib.GaussianNoise(relative=0.01),
                         identifier=jaxvib.ConfigurationSpace())
    res = jaxvib.monte_carlo(study, trials=10_000, key=jax.random.key(0))
    res.summary["matrix_relative_error"]["K"]["quantiles"]
    ```
    """

    model: StructuralModel
    excitation: AbstractExcitation | tuple[AbstractExcitation, ...]
    ts: jax.Array
    noise: eqx.Module
    identifier: AbstractIdentifier
    simulator: AbstractSimulator = Diffrax()

    def __init__(self, *, model, excitation, ts, noise, identifier, simulator=Diffrax()):
        if not isinstance(model, StructuralModel):
            raise TypeError(f"`model` must be a StructuralModel, got {type(model).__name__}.")
        excs = excitation if isinstance(excitation, tuple | list) else (excitation,)
        if not excs or not all(isinstance(e, AbstractExcitation) for e in excs):
            raise TypeError(
                "`excitation` must be a jaxvib excitation or a tuple of them (Harmonic, "
                "BangBang, ...)."
            )
        if not isinstance(identifier, AbstractIdentifier):
            raise TypeError(
                "`identifier` must be a jaxvib identifier such as ConfigurationSpace(), got "
                f"{type(identifier).__name__}."
            )
        if not isinstance(noise, eqx.Module) or not callable(noise):
            raise TypeError(
                "`noise` must be jaxvib.GaussianNoise(...) or an equinox Module called as "
                f"noise(record, *, key=...), got {type(noise).__name__}."
            )
        ts = as_float(ts, "ts", ndim=1)
        check_times(ts, "ts")
        self.model = model
        self.excitation = tuple(excs) if isinstance(excitation, tuple | list) else excitation
        self.ts = ts
        self.noise = noise
        self.identifier = identifier
        self.simulator = simulator

    @property
    def excitations(self) -> tuple[AbstractExcitation, ...]:
        e = self.excitation
        return e if isinstance(e, tuple) else (e,)
