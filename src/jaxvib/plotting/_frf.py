import numpy as np

from .._model import StructuralModel
from .._simulate import frequency_response
from ._common import axes


def plot_frf(model: StructuralModel, omegas, ax=None, *, dof: int = 0, channel: int = 0):
    r"""Receptance magnitude $|H_{ij}(\omega)|$, $H = (K - \omega^2 M + j\omega C)^{-1}B$,
    on log axes, with the undamped natural frequencies marked.

    **Arguments:** `model`; `omegas`: frequencies (rad/s, positive); `ax`: axes (default a
    new figure); `dof` (response DOF i) and `channel` (force channel j), default 0.

    **Returns:** the Axes.
    """
    if not isinstance(model, StructuralModel):
        raise TypeError(f"`model` must be a StructuralModel, got {type(model).__name__}.")
    w = np.asarray(omegas, dtype=float).ravel()
    if w.size == 0 or np.any(w <= 0) or not np.all(np.isfinite(w)):
        raise ValueError("`omegas` must hold positive, finite frequencies (rad/s).")
    if not (0 <= dof < model.n and 0 <= channel < model.r):
        raise ValueError(
            f"`dof` must be in [0, {model.n}) and `channel` in [0, {model.r}), got {dof}, "
            f"{channel}."
        )
    H = np.asarray(frequency_response(model, w))[:, dof, channel]
    ax = axes(ax)
    ax.loglog(w, np.abs(H), label=f"|H[{dof + 1},{channel + 1}]|")
    for wn in np.asarray(model.natural_frequencies()):
        if w.min() <= wn <= w.max():
            ax.axvline(wn, color="0.8", lw=0.8, ls="--")
    ax.set_xlabel(r"$\omega$ (rad/s)")
    ax.set_ylabel("receptance (m/N)")
    ax.legend(fontsize="small")
    return ax
