"""Plots of jaxvib objects (matplotlib only here; install the `plot` extra).

Every function takes jaxvib objects, draws on `ax` (a new figure's axes when None) and
returns the Axes. matplotlib is imported only when a function is called, so
`import jaxvib.plotting` works without it.
"""

from ._eigenvalues import plot_eigenvalues as plot_eigenvalues
from ._frf import plot_frf as plot_frf
from ._modes import plot_modes as plot_modes
from ._record import plot_record as plot_record
from ._stabilisation import (
    plot_frf_overlay as plot_frf_overlay,
    plot_stabilisation as plot_stabilisation,
)
from ._study import (
    plot_eigenvalue_errors as plot_eigenvalue_errors,
    plot_error_histogram as plot_error_histogram,
    plot_error_vs as plot_error_vs,
    plot_error_vs_noise as plot_error_vs_noise,
)

__all__ = [
    "plot_eigenvalue_errors",
    "plot_eigenvalues",
    "plot_error_histogram",
    "plot_error_vs",
    "plot_error_vs_noise",
    "plot_frf",
    "plot_frf_overlay",
    "plot_modes",
    "plot_record",
    "plot_stabilisation",
]
