"""Monte Carlo noise and sampling studies: vmapped, sharded, resumable."""

from ._devices import use_host_devices as use_host_devices
from ._monte_carlo import (
    MonteCarloResult as MonteCarloResult,
    Sweep as Sweep,
    monte_carlo as monte_carlo,
    sweep as sweep,
)
from ._settings import Study as Study
from ._store import StoreWarning as StoreWarning
