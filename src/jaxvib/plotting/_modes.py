import numpy as np

from .._model import StructuralModel
from ._common import axes


def plot_modes(model: StructuralModel, ax=None, *, modes=None):
    r"""Undamped mode shapes (Eqs. 34-35) against the DOF index, each scaled to unit peak,
    labelled with its natural frequency (rad/s).

    **Arguments:** `model`: a [`jaxvib.StructuralModel`][]; `ax`: axes (default a new
    figure); `modes`: indices of the modes to draw (default all, lowest first).

    **Returns:** the Axes.
    """
    if not isinstance(model, StructuralModel):
        raise TypeError(f"`model` must be a StructuralModel, got {type(model).__name__}.")
    omega, E = (np.asarray(q) for q in model.modes())
    ax = axes(ax)
    dof = np.arange(1, model.n + 1)
    for i in range(model.n) if modes is None else modes:
        shape = E[:, i] / np.max(np.abs(E[:, i]))
        if shape[np.argmax(np.abs(shape))] < 0:  # a fixed sign convention: peak upwards
            shape = -shape
        ax.plot(dof, shape, marker="o", label=f"{omega[i]:.4g} rad/s")
    ax.axhline(0.0, color="0.7", lw=0.8)
    ax.set_xticks(dof)
    ax.set_xlabel("DOF")
    ax.set_ylabel("mode shape (unit peak)")
    ax.legend(fontsize="small", ncol=2)
    return ax
