"""The preparation of a `Study` into grid points: noise-free records, the truth, and the
compressed data of the exact Wishart path."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._identify import AbstractIdentifier
from .._measure import GaussianNoise
from .._record import TimeRecord
from .._simulate import simulate
from ._settings import Study

# Raw channels in the order the compressed (Gram square-root) records store them.
CHANNELS = ("a", "v", "x", "f")


class Compressed(eqx.Module):
    """What the exact Wishart sampler needs of one noise-free record: the triangular factor
    R of its thin QR (q x q, over the samples with weight 1), the noise standard deviation
    of each raw column (0 where no noise), the force distribution B, and the number of
    kept samples (`small_dof` = rows - q when that is < k, the number of noisy columns
    `noisy`: a singular Wishart)."""

    R: jax.Array
    sigma: jax.Array
    B: jax.Array | None
    rows: jax.Array
    small_dof: int | None = eqx.field(static=True)
    layout: tuple[tuple[str, int], ...] = eqx.field(static=True)
    noisy: tuple[int, ...] = eqx.field(static=True)


class Point(eqx.Module):
    """One prepared grid point: noise-free records and everything a trial needs."""

    records: tuple[TimeRecord, ...]
    noise: eqx.Module
    identifier: AbstractIdentifier
    truth: dict[str, jax.Array]
    true_eigenvalues: jax.Array
    n_samples: jax.Array
    min_samples: int = eqx.field(static=True)
    compressed: tuple[Compressed, ...] | None


def layout(record: TimeRecord) -> tuple[tuple[str, int], ...]:
    return tuple(
        (q, getattr(record, q).shape[1]) for q in CHANNELS if getattr(record, q) is not None
    )


def stack(record: TimeRecord, lay) -> jax.Array:
    return jnp.concatenate([getattr(record, q) for q, _ in lay], axis=1)


def unstack(Y: jax.Array, lay, B) -> TimeRecord:
    """A record whose rows are the rows of Y (a square root of a Gram matrix): every
    least-squares identifier that is linear in the rows gives the same estimate from it as
    from any record with the same Gram matrix."""
    parts, start = {}, 0
    for q, w in lay:
        parts[q] = Y[:, start : start + w]
        start += w
    return TimeRecord(t=jnp.arange(Y.shape[0], dtype=jnp.float64), B=B, **parts)


def with_level(noise, level):
    """The noise model with its level replaced (relative or absolute, whichever it uses)."""
    if not isinstance(noise, GaussianNoise):
        raise ValueError(
            "`noise_levels` sweeps need `noise=jaxvib.GaussianNoise(...)`; a custom noise "
            "model has no level to change: build one Study per level instead."
        )
    level = jnp.asarray(level, dtype=jnp.float64)
    if noise.relative is not None:
        return GaussianNoise(relative=level, on=noise.on)
    return GaussianNoise(absolute=level, on=noise.on)


def traced_noise(noise):
    """Python-number levels as arrays, so all noise levels share one compilation."""
    if isinstance(noise, GaussianNoise):
        lvl = noise.relative if noise.relative is not None else noise.absolute
        return with_level(noise, lvl)
    return noise


def wishart_supported(study: Study, records) -> str | None:
    """None when the exact fast path applies; else the reason it does not."""
    if not isinstance(study.noise, GaussianNoise):
        return "the noise model is not GaussianNoise"
    if not study.identifier.gram_sufficient:
        return (
            f"{type(study.identifier).__name__} is not gram_sufficient (its estimate is not "
            "a function of the Gram matrix of the raw columns [a v x f])"
        )
    for rec in records:
        w = None if rec.weights is None else np.asarray(rec.weights)
        if w is not None and not np.all((w == 0) | (w == 1)):
            return "the record weights are not all 0 or 1"
        rows = rec.m if w is None else int(np.sum(w))
        if rows < stack(rec, layout(rec)).shape[1]:
            return "a record has fewer weighted samples than raw columns"
    return None


def compress(record: TimeRecord, noise: GaussianNoise) -> Compressed:
    """Thin QR of the noise-free data [a v x f] over the samples with weight 1."""
    lay = layout(record)
    D = np.asarray(stack(record, lay))
    sig = [
        np.asarray(noise.sigma(getattr(record, q)))
        if q in noise.on
        else np.zeros(getattr(record, q).shape[1])
        for q, _ in lay
    ]
    if record.weights is not None:
        D = D[np.asarray(record.weights) > 0]
    R = np.linalg.qr(D, mode="r")
    sigma = np.concatenate(sig)
    k = int(np.sum(sigma > 0))
    return Compressed(
        R=jnp.asarray(R),
        sigma=jnp.asarray(sigma),
        B=record.B,
        rows=jnp.asarray(float(D.shape[0])),
        small_dof=None if D.shape[0] >= D.shape[1] + k else int(D.shape[0] - D.shape[1]),
        layout=lay,
        noisy=tuple(int(i) for i in np.flatnonzero(sigma > 0)),
    )


def simulate_all(study: Study, excitations) -> list[TimeRecord]:
    return [simulate(study.model, e, study.ts, simulator=study.simulator) for e in excitations]


def mask(ts: np.ndarray, dt: float | None, duration: float | None) -> np.ndarray | None:
    """0/1 weights selecting every k-th sample (dt = k * base spacing) of the first
    `duration` seconds."""
    w = np.ones(ts.shape[0])
    if dt is not None:
        base = np.diff(ts)
        if not np.allclose(base, base[0], rtol=1e-9, atol=0):
            raise ValueError("`sampling_intervals` sweeps need a uniformly spaced `ts`.")
        k = dt / base[0]
        if k < 1 - 1e-9 or abs(k - round(k)) > 1e-6:
            raise ValueError(
                f"sampling interval {dt} is not a multiple of the spacing of `ts` "
                f"({base[0]}): choose `ts` on the finest grid, dt = k * spacing."
            )
        w[np.arange(ts.shape[0]) % round(k) != 0] = 0.0
    if duration is not None:
        if duration <= 0:
            raise ValueError(f"record lengths must be positive, got {duration}.")
        w[ts - ts[0] > duration * (1 + 1e-12)] = 0.0
    return None if np.all(w == 1) else w


def prepare(study: Study, record_list, noise, dt=None, duration=None, fast=True) -> Point:
    ts = np.asarray(study.ts)
    w = mask(ts, dt, duration)
    recs = tuple(
        r if w is None else TimeRecord(t=r.t, x=r.x, v=r.v, a=r.a, f=r.f, B=r.B, weights=w)
        for r in record_list
    )
    truth = study.identifier.truth(study.model)
    lam = study.model.eigenvalues()
    n_samples = sum(
        int(r.m if r.weights is None else np.sum(np.asarray(r.weights) > 0)) for r in recs
    )
    comp = None
    if fast and wishart_supported(study, recs) is None:
        comp = tuple(compress(r, noise) for r in recs)
    return Point(
        records=recs,
        noise=noise,
        identifier=study.identifier,
        truth=truth,
        true_eigenvalues=lam,
        n_samples=jnp.asarray(n_samples),
        min_samples=study.identifier.min_samples(study.model.n, study.model.r),
        compressed=comp,
    )
