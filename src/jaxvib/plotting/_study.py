"""Plots of Monte Carlo studies (matplotlib only here)."""

import numpy as np

from .._study import MonteCarloResult, Sweep

_LABELS = {
    "noise_level": "noise level",
    "sampling_interval": "sampling interval (s)",
    "record_length": "record length (s)",
    "excitation": "excitation",
}


def _axes(ax):
    if ax is None:
        import matplotlib.pyplot as plt

        _, ax = plt.subplots()
    return ax


def plot_error_vs(sweep: Sweep, axis: str = "noise_level", quantity: str = "K", *, ax=None):
    """Median relative error of one identified matrix (with the 25-75% band) versus a sweep
    axis; one line per combination of the other axes.

    **Arguments:** `sweep` from [`jaxvib.sweep`][]; `axis`: `"noise_level"`,
    `"sampling_interval"`, `"record_length"` or `"excitation"`; `quantity`: a matrix name
    (`"M"`, `"C"`, `"K"`, or `"MinvK"`, ... for StateSpace); `ax`: Axes to draw into.

    **Returns:** the matplotlib Axes.
    """
    if axis not in sweep.axes:
        raise ValueError(f"the sweep has no axis {axis!r}; it has {list(sweep.axes)}.")
    ax = _axes(ax)
    others = [a for a in sweep.axes if a != axis]
    groups: dict[tuple, list] = {}
    for pt, res in zip(sweep.points, sweep.results, strict=True):
        groups.setdefault(tuple(pt[a] for a in others), []).append((pt[axis], res))
    for key, rows in groups.items():
        rows.sort(key=lambda r: r[0])
        xs = np.array([r[0] for r in rows], dtype=float)
        qs = np.array([r[1].summary["matrix_relative_error"][quantity]["quantiles"] for r in rows])
        lv = list(rows[0][1].summary["matrix_relative_error"][quantity]["levels"])
        label = ", ".join(f"{_LABELS.get(a, a)} {v:g}" for a, v in zip(others, key, strict=True))
        (line,) = ax.plot(xs, qs[:, lv.index(0.5)], "o-", label=label or quantity)
        ax.fill_between(
            xs, qs[:, lv.index(0.25)], qs[:, lv.index(0.75)], alpha=0.2, color=line.get_color()
        )
    if axis == "noise_level":
        ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(_LABELS.get(axis, axis))
    ax.set_ylabel(f"relative error of {quantity} (median, 25-75%)")
    if len(groups) > 1 or others:
        ax.legend(fontsize="small")
    return ax


def plot_error_histogram(result: MonteCarloResult, quantity: str = "K", *, bins: int = 40, ax=None):
    """Histogram of one matrix's relative error over the successful trials, with the median.

    **Returns:** the matplotlib Axes.
    """
    ax = _axes(ax)
    err = result.errors[quantity][result.successful]
    ax.hist(err, bins=bins, alpha=0.8)
    ax.axvline(np.median(err), color="k", ls="--", label=f"median {np.median(err):.3g}")
    ax.set_xlabel(f"relative error of {quantity}")
    ax.set_ylabel("trials")
    ax.legend(fontsize="small")
    return ax


def plot_eigenvalue_errors(result: MonteCarloResult, *, ax=None):
    """Bias and standard deviation of each eigenvalue's relative error (one bar per
    eigenvalue with positive imaginary part, or every eigenvalue when some are real).

    **Returns:** the matplotlib Axes.
    """
    ax = _axes(ax)
    s = result.summary["eigenvalue_relative_error"]
    idx = np.arange(s["mean"].shape[0])
    ax.bar(idx, s["mean"], yerr=s["std"], capsize=2)
    ax.set_xlabel("eigenvalue (sorted by damped frequency)")
    ax.set_ylabel("relative error |dlambda| / |lambda| (mean +- std)")
    return ax


def save_study_figures(sweep: Sweep, out) -> list:
    """Write `error_vs_<axis>.png` for each swept axis and `histograms.png` (errors of the
    first grid point) into the folder `out`, with the non-interactive Agg backend. Returns
    the paths written. Raises ImportError when matplotlib is missing."""
    import pathlib

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = pathlib.Path(out)
    names = list(sweep.results[0].errors)
    written = []

    def row():
        fig, axs = plt.subplots(1, len(names), figsize=(4 * len(names), 3.2), squeeze=False)
        return fig, axs[0]

    for axis in sweep.axes:
        if axis == "excitation":
            continue
        fig, axs = row()
        for ax, nm in zip(axs, names, strict=True):
            plot_error_vs(sweep, axis, nm, ax=ax)
        fig.tight_layout()
        fig.savefig(out / f"error_vs_{axis}.png", dpi=110)
        plt.close(fig)
        written.append(out / f"error_vs_{axis}.png")
    fig, axs = row()
    for ax, nm in zip(axs, names, strict=True):
        plot_error_histogram(sweep.results[0], nm, ax=ax)
    fig.tight_layout()
    fig.savefig(out / "histograms.png", dpi=110)
    plt.close(fig)
    written.append(out / "histograms.png")
    return written


def plot_error_vs_noise(sweep: Sweep, quantity: str = "K", *, bound=None, ax=None):
    r"""Root-mean-square relative error of one identified matrix versus the noise level,
    with a lower bound (the Cramér-Rao bound) drawn as a line.

    The RMS error $\sqrt{\mathrm{mean}(\|\hat X - X\|_F^2)}/\|X\|_F$ over the successful
    trials is the quantity an efficient estimator's bound applies to (the bound is on the
    covariance, $\sqrt{\mathrm{tr}\,\mathrm{CRB}_X}/\|X\|_F$).

    **Arguments:** `sweep` from [`jaxvib.sweep`][] with a `noise_levels` axis; `quantity`:
    a matrix name; `bound`: the bound's relative RMS error at each noise level (a
    sequence in the order of the sweep's levels, or a callable `level -> bound`), or None
    to read `summary["bound"][quantity]` of each grid point where the study stored it
    (and draw no bound otherwise); `ax`: Axes to draw into.

    **Returns:** the matplotlib Axes.
    """
    if "noise_level" not in sweep.axes:
        raise ValueError(f"the sweep has no noise_level axis; it has {list(sweep.axes)}.")
    ax = _axes(ax)
    levels = [float(v) for v in sweep.axes["noise_level"]]
    rms = {}
    stored = {}
    for pt, res in zip(sweep.points, sweep.results, strict=True):
        lv = float(pt["noise_level"])
        ok = res.successful
        e = np.asarray(res.errors[quantity])[ok]
        rms.setdefault(lv, []).append(np.sqrt(np.mean(e**2)) if e.size else np.nan)
        b = res.summary.get("bound", {}).get(quantity) if isinstance(res.summary, dict) else None
        if b is not None:
            stored.setdefault(lv, []).append(float(b))
    xs = np.array(sorted(rms))
    ax.plot(xs, [np.nanmean(rms[x]) for x in xs], "o-", label=f"{quantity}: RMS relative error")
    if bound is None and stored:
        bx = np.array(sorted(stored))
        by = np.array([np.mean(stored[x]) for x in bx])
    elif bound is not None:
        bx = np.array(levels)
        by = np.array([bound(x) for x in bx] if callable(bound) else bound, dtype=float)
        if by.shape != bx.shape:
            raise ValueError(
                f"`bound` must give one value per noise level ({bx.size}), got shape {by.shape}."
            )
        order = np.argsort(bx)
        bx, by = bx[order], by[order]
    else:
        bx = None
    if bx is not None:
        ax.plot(bx, by, "k--", label="Cramér-Rao bound")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(_LABELS["noise_level"])
    ax.set_ylabel(f"relative RMS error of {quantity}")
    ax.legend(fontsize="small")
    return ax
