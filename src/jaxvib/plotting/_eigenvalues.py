import numpy as np

from .._model import AbstractModel
from ._common import axes


def plot_eigenvalues(*models_or_arrays, labels=None, ax=None):
    r"""Eigenvalues $\lambda = -\alpha \pm j\omega_d$ in the s-plane, one marker set per
    argument: compare a true model with identified ones.

    **Arguments:** any number of models ([`jaxvib.AbstractModel`][]: structural or
    state-space) or arrays of complex eigenvalues; `labels`: one name per argument
    (default "model 1", ...); `ax`: axes (default a new figure).

    **Returns:** the Axes.
    """
    if not models_or_arrays:
        raise ValueError("give at least one model or array of eigenvalues.")
    if labels is None:
        labels = [f"model {i + 1}" for i in range(len(models_or_arrays))]
    if len(labels) != len(models_or_arrays):
        raise ValueError(
            f"`labels` must name each of the {len(models_or_arrays)} arguments, got {len(labels)}."
        )
    ax = axes(ax)
    markers = "ox+^sdv*"
    for i, (item, label) in enumerate(zip(models_or_arrays, labels, strict=True)):
        lam = item.eigenvalues() if isinstance(item, AbstractModel) else item
        lam = np.asarray(lam).astype(complex).ravel()
        filled = markers[i % len(markers)] in "ox+"
        ax.scatter(
            lam.real,
            lam.imag,
            marker=markers[i % len(markers)],
            label=label,
            **({} if filled else {"facecolors": "none", "edgecolors": f"C{i}"}),
        )
    ax.axvline(0.0, color="0.7", lw=0.8)
    ax.axhline(0.0, color="0.7", lw=0.8)
    ax.set_xlabel(r"Re $\lambda$ (1/s)")
    ax.set_ylabel(r"Im $\lambda$ (rad/s)")
    ax.legend(fontsize="small")
    return ax
