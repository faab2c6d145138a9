"""Initial modal estimates from the power spectral density of a free response."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._solution import RESULTS, raise_if_failed
from ._data import free_response
from ._solution import DampedModes, ModalFit

_HANN_HALF_POWER_BINS = 0.72  # half the -3 dB width of the Hann main lobe, in FFT bins


def _side_base(height, env, width: int):
    # For every k: the lowest envelope value between k and the first envelope value above
    # height[k] within `width` samples to the right (the whole window if none is higher).
    # Empty (an envelope above height[k] at k itself: a sidelobe or shoulder) gives +inf.
    n = height.shape[0]
    z = jnp.concatenate([env, jnp.full((width,), jnp.min(env))])
    win = z[jnp.arange(n)[:, None] + jnp.arange(width + 1)[None, :]]
    higher = win > height[:, None]
    first = jnp.where(jnp.any(higher, axis=1), jnp.argmax(higher, axis=1), width + 1)
    before = jnp.arange(width + 1)[None, :] < first[:, None]
    return jnp.min(jnp.where(before, win, jnp.inf), axis=1)


def spectral_peaks(
    record,
    n_modes: int | None = None,
    *,
    quantity: str | None = None,
    pad: int = 8,
    prominence: float = 1.0,
    window_bins: int = 12,
    throw: bool = True,
) -> ModalFit:
    r"""Modal estimates from peaks of the power spectral density, summed over channels, of
    a free response: the paper's advice to start Gauss-Newton from the psd plot.

    The record is Hann-windowed and zero-padded `pad` times; local maxima of
    $\log_{10}$ PSD are ranked by their prominence (height above the higher of the two
    lowest points of the spectrum's upper envelope between the peak and the nearest higher
    point, within `window_bins` resolution bins, on either side; the envelope keeps the
    window's sidelobes from counting as peaks), and each frequency is
    refined by a parabola through the three log-PSD values around the peak. The damping
    factor is the half-power half-width less the window's own. Closely spaced modes whose
    half-power bands overlap merge into one peak: use [`jaxvib.era`][] for those.

    **Arguments:**

    - `record`: a free-response [`jaxvib.TimeRecord`][] on a uniform grid.
    - `n_modes`: how many peaks to keep (static; works under `jit`). `None` keeps every
      peak with prominence above `prominence` decades (not under `jit`).
    - `quantity`: `"x"` (default), `"v"` or `"a"`.
    - `pad`, `prominence`, `window_bins`: zero-padding factor, prominence threshold
      (decades of PSD) and the prominence window (resolution bins).

    - `throw`: raise when the estimates are not finite (`nonfinite_data`); with
      `throw=False` the code is in `result`.

    **Returns:** a [`jaxvib.ModalFit`][] whose `value` is a [`jaxvib.DampedModes`][] with
    `alpha`, `omega` and amplitudes `C`, `S` (real and imaginary parts of the spectrum at
    the peak bin: correct in shape across channels, not in scale); `stats`:
    `prominence` (decades, per kept peak), `iterations` (0).
    """
    tau, X, w = free_response(record, quantity, "spectral_peaks")
    logP, prom, F, dw = _spectrum(tau, X, w, pad, window_bins)
    if n_modes is None:
        count = int(np.sum(np.asarray(prom) > prominence))
        if count == 0:
            raise ValueError(
                "spectral_peaks found no peak with prominence above "
                f"{prominence} decades; lower `prominence` or give `n_modes`."
            )
        n_modes = count
    modes, kept = _peaks(logP, prom, F, dw, n_modes, pad)
    ok = jnp.all(jnp.isfinite(modes.alpha)) & jnp.all(jnp.isfinite(modes.omega))
    result = RESULTS.where(ok, RESULTS.successful, RESULTS.nonfinite_data)
    stats = {"prominence": kept, "iterations": jnp.asarray(0)}
    sol = ModalFit(value=modes, result=result, stats=stats)
    return raise_if_failed(sol, "spectral_peaks") if throw else sol


@eqx.filter_jit
def _spectrum(tau, X, w, pad: int, window_bins: int):
    m = X.shape[0]
    dt = tau[1] - tau[0]
    N = pad * m
    win = 0.5 - 0.5 * jnp.cos(2 * jnp.pi * jnp.arange(m) / m)
    F = jnp.fft.rfft(X * (win * w)[:, None], n=N, axis=0)
    P = jnp.sum(jnp.abs(F) ** 2, axis=1)
    logP = jnp.log10(jnp.maximum(P, jnp.finfo(P.dtype).tiny * 1e10))
    dw = 2 * jnp.pi / (N * dt)
    interior = (
        jnp.zeros_like(logP, dtype=bool)
        .at[1:-1]
        .set((logP[1:-1] > logP[:-2]) & (logP[1:-1] >= logP[2:]))
    )
    W = window_bins * pad
    # The upper envelope (running max over two resolution bins each side) fills the nulls
    # between the window's sidelobes, so a sidelobe has no prominence of its own.
    env = jax.lax.reduce_window(logP, -jnp.inf, jax.lax.max, (4 * pad + 1,), (1,), "SAME")
    right = _side_base(logP, env, W)
    left = _side_base(logP[::-1], env[::-1], W)[::-1]
    base = jnp.maximum(left, right)
    prom = jnp.where(interior, logP - base, -jnp.inf)
    return logP, prom, F, dw


@eqx.filter_jit
def _peaks(logP, prom, F, dw, n_modes: int, pad: int):
    _, idx = jax.lax.top_k(prom, n_modes)
    idx = jnp.sort(idx)
    idx = jnp.clip(idx, 1, logP.shape[0] - 2)
    l, c, r = logP[idx - 1], logP[idx], logP[idx + 1]
    den = l - 2 * c + r
    delta = jnp.where(den < 0, 0.5 * (l - r) / jnp.where(den < 0, den, -1.0), 0.0)
    omega = (idx + delta) * dw
    # Half-power half-width: log10(2) decades (3 dB) below the interpolated peak, each side.
    peak = c - 0.25 * (l - r) * delta
    half = peak - jnp.log10(2.0)
    k = jnp.arange(logP.shape[0])

    def halfwidth(i, h):
        below = logP < h
        left = jnp.max(jnp.where(below & (k < i), k, 0))
        right = jnp.min(jnp.where(below & (k > i), k, logP.shape[0] - 1))
        return 0.5 * (right - left)

    hw = jax.vmap(halfwidth)(idx, half)
    alpha = jnp.maximum(hw - _HANN_HALF_POWER_BINS * pad, 0.1 * pad) * dw
    alpha = jnp.minimum(alpha, 0.5 * omega)
    amp = F[idx].T  # (p, k)
    return DampedModes(alpha=alpha, omega=omega, C=amp.real, S=amp.imag), prom[idx]
