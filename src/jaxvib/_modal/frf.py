r"""FRF estimates from random-excitation records (Welch averaging): H1, H2, coherence."""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Complex, Float

from .. import _linalg
from .._record import TimeRecord


class FRFEstimate(eqx.Module):
    r"""Frequency response estimates from averaged cross-spectra.

    **Fields:** `omega` (K,) rad/s; `H1` (K, p, r) $= G_{yu} G_{uu}^{-1}$ (unbiased under
    output noise); `H2` (K, p, r) $= G_{yy} / G_{uy}$ per output-input pair (unbiased under
    input noise; r = 1 only, else NaN); `coherence` (K, p): ordinary coherence for one input,
    multiple coherence $G_{yu} G_{uu}^{-1} G_{uy} / G_{yy}$ for several.
    """

    omega: Float[Array, " K"]
    H1: Complex[Array, "K p r"]
    H2: Complex[Array, "K p r"]
    coherence: Float[Array, "K p"]


@eqx.filter_jit
def _spectra(u, y, dt, nperseg: int):
    m = u.shape[0]
    step = nperseg // 2
    nseg = (m - nperseg) // step + 1
    starts = jnp.arange(nseg) * step
    idx = starts[:, None] + jnp.arange(nperseg)[None, :]
    win = 0.5 - 0.5 * jnp.cos(2 * jnp.pi * jnp.arange(nperseg) / nperseg)  # periodic Hann

    def segs(z):
        zs = z[idx] - jnp.mean(z[idx], axis=1, keepdims=True)  # (nseg, nperseg, c)
        return jnp.fft.rfft(zs * win[None, :, None], axis=1)

    U, Y = segs(u), segs(y)
    Guu = jnp.einsum("skr,skq->krq", jnp.conj(U), U) / nseg
    Gyu = jnp.einsum("skp,skr->kpr", Y, jnp.conj(U)) / nseg
    Gyy = jnp.einsum("skp,skp->kp", jnp.conj(Y), Y).real / nseg
    omega = 2 * jnp.pi * jnp.fft.rfftfreq(nperseg, dt)
    return omega, Guu, Gyu, Gyy


def frf_estimate(
    record: TimeRecord, *, nperseg: int = 512, quantity: str | None = None
) -> FRFEstimate:
    r"""H1, H2 and coherence from a random-excitation record by Welch averaging (periodic
    Hann window, 50 % overlap, segment means removed).

    **Arguments:** `record` with inputs `f` and a response; `nperseg` samples per segment
    (frequency resolution $2\pi/(n_{seg}\Delta t)$); `quantity` `"x"`, `"v"` or `"a"`
    (default the highest derivative measured: accelerance for accelerations).

    **Returns:** an `FRFEstimate` (the zero-frequency bin is dropped).
    """
    if record.f is None:
        raise ValueError("`record` has no inputs `f`: an FRF needs the measured excitation.")
    qs = [q for q in ("x", "v", "a") if getattr(record, q) is not None]
    q = qs[-1] if quantity is None else quantity
    if getattr(record, q, None) is None:
        raise ValueError(f"`quantity` {q!r} is not in the record (measured: {', '.join(qs)}).")
    if not 8 <= nperseg <= record.m:
        raise ValueError(
            f"`nperseg` must be between 8 and the record length {record.m}, got {nperseg}."
        )
    dt = record.t[1] - record.t[0]
    omega, Guu, Gyu, Gyy = _spectra(record.f, getattr(record, q), dt, nperseg)
    omega, Guu, Gyu, Gyy = omega[1:], Guu[1:], Gyu[1:], Gyy[1:]
    r = Guu.shape[1]
    # H1 = Gyu Guu^-1 per frequency: solve Guu^T H1^T = Gyu^T.
    H1 = jnp.swapaxes(
        jax.vmap(_linalg.solve)(jnp.swapaxes(Guu, 1, 2), jnp.swapaxes(Gyu, 1, 2)), 1, 2
    )
    if r == 1:
        H2 = (Gyy / jnp.conj(Gyu[:, :, 0]))[:, :, None]
    else:
        H2 = jnp.full_like(H1, jnp.nan)
    coh = jnp.einsum("kpr,kpr->kp", H1, jnp.conj(Gyu)).real / jnp.where(Gyy > 0, Gyy, 1.0)
    return FRFEstimate(omega=omega, H1=H1, H2=H2, coherence=coh)
