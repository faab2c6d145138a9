import numpy as np

from .._modal.frf import FRFEstimate
from .._modal.stabilisation import StabilisationDiagram
from ._common import axes


def plot_stabilisation(diagram: StabilisationDiagram, ax=None):
    """Stabilisation diagram: each pole's natural frequency (rad/s) against the model order.
    Filled circles: stable (frequency, damping and MAC); open circles: stable in frequency
    only; grey dots: the rest. Dashed lines mark the selected physical modes.

    **Arguments:** `diagram` from [`jaxvib.stabilisation_diagram`][]; `ax` (default a new
    figure). **Returns:** the Axes.
    """
    if not isinstance(diagram, StabilisationDiagram):
        raise TypeError(f"`diagram` must be a StabilisationDiagram, got {type(diagram).__name__}.")
    lam = np.asarray(diagram.eigenvalues)
    orders = np.broadcast_to(np.asarray(diagram.orders)[:, None], lam.shape)
    w = np.abs(lam)
    stable = np.asarray(diagram.stable)
    freq_only = np.asarray(diagram.stable_frequency) & np.asarray(diagram.valid) & ~stable
    rest = np.isfinite(w) & ~stable & ~freq_only
    ax = axes(ax)
    ax.plot(w[rest], orders[rest], ".", color="0.7", ms=3, label="not stable")
    ax.plot(
        w[freq_only], orders[freq_only], "o", mfc="none", color="C1", ms=5, label="stable frequency"
    )
    ax.plot(w[stable], orders[stable], "o", color="C0", ms=5, label="stable")
    for f in np.asarray(diagram.frequencies):
        ax.axvline(f, color="C3", lw=0.8, ls="--")
    ax.set_xlabel(r"natural frequency $|\lambda|$ (rad/s)")
    ax.set_ylabel("model order")
    ax.legend(fontsize="small", loc="lower right")
    return ax


def plot_frf_overlay(
    estimate: FRFEstimate, model=None, ax=None, *, output: int = 0, input: int = 0
):
    """Measured FRF estimates (|H1|, |H2| where defined) with the FRF of an identified model
    (anything with `frequency_response(omega) -> (K, p, r)`, e.g. a `RealisationModel`)
    on log axes, and the coherence on a second axis.

    **Arguments:** `estimate` from [`jaxvib.frf_estimate`][]; `model` (optional); `ax`;
    `output`, `input`: channel indices. **Returns:** the Axes of the magnitudes.
    """
    if not isinstance(estimate, FRFEstimate):
        raise TypeError(f"`estimate` must be an FRFEstimate, got {type(estimate).__name__}.")
    p, r = estimate.H1.shape[1:]
    if not (0 <= output < p and 0 <= input < r):
        raise ValueError(
            f"`output` must be in [0, {p}) and `input` in [0, {r}), got {output}, {input}."
        )
    w = np.asarray(estimate.omega)
    ax = axes(ax)
    ax.loglog(w, np.abs(np.asarray(estimate.H1)[:, output, input]), color="C0", lw=1, label="H1")
    H2 = np.asarray(estimate.H2)[:, output, input]
    if np.all(np.isfinite(H2)):
        ax.loglog(w, np.abs(H2), color="C2", lw=0.8, alpha=0.7, label="H2")
    if model is not None:
        Hm = np.asarray(model.frequency_response(estimate.omega))[:, output, input]
        ax.loglog(w, np.abs(Hm), "k--", lw=1.2, label="identified model")
    ax.set_xlabel(r"$\omega$ (rad/s)")
    ax.set_ylabel(f"|H[{output + 1},{input + 1}]|")
    ax.legend(fontsize="small", loc="lower left")
    coh = ax.twinx()
    coh.semilogx(w, np.asarray(estimate.coherence)[:, output], color="0.6", lw=0.6)
    coh.set_ylim(0, 1.05)
    coh.set_ylabel("coherence", color="0.5")
    return ax
