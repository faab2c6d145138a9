"""The Cramér-Rao bound beside a study's empirical errors (`monte_carlo(..., bound=True)`)."""

import numpy as np

from .._measure import GaussianNoise


def study_bound(study, noise) -> dict:
    r"""The Cramér-Rao bound ([`jaxvib.cramer_rao`][]) of the study's experiment: one
    excitation, uniform `ts`, Gaussian noise on the measured response channels in
    `noise.on` (forces known), the state-space structure ($M^{-1}K$, $M^{-1}C$, $D_1$
    free) with the initial state estimated. It bounds any unbiased estimator from the same
    noisy channels, so it sits below every identifier's errors.

    Returns `{name: relative RMS bound}` for `MinvK`, `MinvC`, `D1` (the expected relative
    Frobenius error of an efficient estimator, $\sqrt{\sum \mathrm{std}^2}/\|X\|_F$), and
    `frequencies`, `frequency_std`, `damping_ratios`, `damping_std` (per mode), and the
    `quantities` used."""
    from .._uncertainty import cramer_rao

    if not isinstance(noise, GaussianNoise):
        raise ValueError("bound=True needs `noise=jaxvib.GaussianNoise(...)` in the Study.")
    excs = study.excitations
    if len(excs) != 1:
        raise ValueError(
            "bound=True needs a Study with one excitation (the bound of stacked tests is not "
            "implemented); run one Study per excitation."
        )
    ts = np.asarray(study.ts)
    dt = np.diff(ts)
    if not np.allclose(dt, dt[0], rtol=1e-9, atol=0):
        raise ValueError("bound=True needs uniformly spaced `ts` (the bound's ZOH recursion).")
    quantities = tuple(q for q in ("x", "v", "a") if q in noise.on)
    if not quantities:
        raise ValueError("bound=True needs noise on at least one of x, v, a (`noise.on`).")
    crb = cramer_rao(study.model, excs[0], study.ts, noise=noise, quantities=quantities)
    out = {k: float(crb.relative_std(k)) for k in crb.matrices}
    out.update(
        frequencies=np.asarray(crb.frequencies),
        frequency_std=np.asarray(crb.frequency_std),
        damping_ratios=np.asarray(crb.damping_ratios),
        damping_std=np.asarray(crb.damping_std),
        quantities=list(quantities),
    )
    return out
