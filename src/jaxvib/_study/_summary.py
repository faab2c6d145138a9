"""Summary statistics with Monte Carlo standard errors (numpy, after the trials)."""

import numpy as np

QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)


def describe(x: np.ndarray, levels=QUANTILES) -> dict:
    r"""Mean, standard deviation and quantiles over axis 0 with their Monte Carlo standard
    errors: $s/\sqrt N$ for the mean; the delta method $\sqrt{(m_4 - s^4)/(4 s^2 N)}$ for
    the standard deviation; for a quantile p, half the distance between the order
    statistics at $p \pm \sqrt{p(1-p)/N}$ (a distribution-free one-sigma interval).

    With one value (N = 1) the spread is unknown: `std` and every standard error are NaN
    (not 0), and `note` says so."""
    x = np.asarray(x, dtype=np.float64)
    N = x.shape[0]
    out = {"count": int(N), "levels": np.asarray(levels)}
    if N == 0:
        nan = np.full(x.shape[1:], np.nan)
        qn = np.full((len(levels),) + x.shape[1:], np.nan)
        out.update(mean=nan, mean_se=nan, std=nan, std_se=nan, quantiles=qn, quantiles_se=qn)
        return out
    mean = x.mean(axis=0)
    var = x.var(axis=0, ddof=1) if N > 1 else np.zeros(x.shape[1:])
    std = np.sqrt(var)
    m4 = np.mean((x - mean) ** 4, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        std_se = np.where(var > 0, np.sqrt(np.clip(m4 - var**2, 0, None) / (4 * var * N)), 0.0)
    lv = np.asarray(levels)
    half = np.sqrt(lv * (1 - lv) / N)
    # One selection pass for the quantiles and the ends of their intervals.
    both = np.concatenate([lv, np.clip(lv - half, 0, 1), np.clip(lv + half, 0, 1)])
    q, lo, hi = np.split(np.quantile(x, both, axis=0), 3)
    out.update(
        mean=mean,
        mean_se=std / np.sqrt(N),
        std=std,
        std_se=std_se,
        quantiles=q,
        quantiles_se=(hi - lo) / 2,
    )
    if N == 1:
        for k in ("std", "mean_se", "std_se", "quantiles_se"):
            out[k] = np.full(np.shape(out[k]), np.nan)
        out["note"] = (
            "one successful trial: its spread and every Monte Carlo standard error are "
            "unknown (NaN); run more trials."
        )
    return out


def summarise(eigenvalues, true_eigenvalues, errors, estimates, truth, ok, counts) -> dict:
    """The summary of [`jaxvib.MonteCarloResult`][] over the successful trials `ok`."""
    lam = eigenvalues[ok]
    e = lam - true_eigenvalues[None, :]
    return {
        "trials": int(ok.shape[0]),
        "successful": int(np.sum(ok)),
        "result_counts": counts,
        "eigenvalue_real_error": describe(e.real),
        "eigenvalue_imag_error": describe(e.imag),
        "eigenvalue_relative_error": describe(np.abs(e) / np.abs(true_eigenvalues)[None, :]),
        "matrix_relative_error": {k: describe(v[ok]) for k, v in errors.items()},
        "estimate_error": {
            k: describe(v[ok] - np.asarray(truth[k])[None]) for k, v in estimates.items()
        },
    }


def to_jsonable(obj):
    """Nested dicts of numpy arrays as JSON-ready lists (complex as [re, im])."""
    if isinstance(obj, dict):
        return {k: to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray | np.generic):
        a = np.asarray(obj)
        if np.iscomplexobj(a):
            return np.stack([a.real, a.imag], axis=-1).tolist()
        return a.tolist()
    return obj
