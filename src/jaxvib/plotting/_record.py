import numpy as np

from .._record import TimeRecord
from ._common import axes

_LABELS = {
    "x": "displacement",
    "v": "velocity",
    "a": "acceleration",
    "f": "force",
}


def plot_record(record: TimeRecord, quantity: str = "x", ax=None, *, channels=None):
    """Time histories of one quantity of a [`jaxvib.TimeRecord`][], one line per channel.

    **Arguments:** `record`; `quantity`: `"x"`, `"v"`, `"a"` or `"f"`; `ax`: axes to draw
    on (default a new figure); `channels`: indices to draw (default all).

    **Returns:** the Axes.
    """
    if not isinstance(record, TimeRecord):
        raise TypeError(f"`record` must be a TimeRecord, got {type(record).__name__}.")
    if quantity not in _LABELS:
        raise ValueError(f"`quantity` must be one of {tuple(_LABELS)}, got {quantity!r}.")
    data = getattr(record, quantity)
    if data is None:
        raise ValueError(f"the record has no `{quantity}` ({_LABELS[quantity]}) to plot.")
    data = np.asarray(data)
    idx = range(data.shape[1]) if channels is None else channels
    ax = axes(ax)
    t = np.asarray(record.t)
    name = "channel" if quantity == "f" else "DOF"
    for i in idx:
        ax.plot(t, data[:, i], label=f"{name} {i + 1}")
    ax.set_xlabel("t (s)")
    ax.set_ylabel(_LABELS[quantity])
    if data.shape[1] <= 10:
        ax.legend(fontsize="small", ncol=2)
    return ax
