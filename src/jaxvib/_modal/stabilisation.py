r"""Stabilisation diagram of the subspace identifier: poles over a range of model orders
from one SVD, stability between consecutive orders, and the automatic choice of the
physical modes by clustering the stable poles."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Complex, Float, Int

from .. import _linalg
from .._identify.subspace import (
    _DERIVATIVE,
    Subspace,
    _lstsq_min_norm,
    _observability_svd,
    _unit_rms,
)
from .validation import _mac


class StabilityCriteria(eqx.Module):
    """When a pole is "stable" between consecutive orders, and which clusters are modes.

    **Arguments:** `frequency` (relative change of the natural frequency, default 1 %),
    `damping` (relative change of the damping ratio, 5 %), `mac` (least MAC of the shapes,
    0.98), `max_damping` (poles with a larger damping ratio, or a non-positive one, are
    never physical: 0.5), `min_fraction` (a cluster of stable poles is a mode when it holds
    poles from at least this fraction of the orders, 0.3), `cluster_frequency` (relative
    width of a cluster, 1 %).
    """

    frequency: float = 0.01
    damping: float = 0.05
    mac: float = 0.98
    max_damping: float = 0.5
    min_fraction: float = 0.3
    cluster_frequency: float = 0.01


class StabilisationDiagram(eqx.Module):
    """Poles of every order and the modes chosen from them.

    **Fields:**

    - `orders`: (q,) model orders (state dimensions).
    - `eigenvalues`: (q, N_max) continuous eigenvalues of each order in its upper half
      plane (Im > 0), NaN-padded; `shapes` (q, p, N_max) their displacement shapes at the
      sensors (largest entry 1).
    - `valid`: poles that exist at that order with 0 < zeta < `max_damping`.
    - `stable_frequency`, `stable_damping`, `stable_mac`: each criterion against the
      nearest pole of the previous order; `stable`: all three (and valid).
    - `singular_values`: of the projected Hankel block (the order shows as a gap).
    - `frequencies`, `damping_ratios` (k,), `mode_shapes` (p, k), `counts` (k,): the
      selected physical modes (cluster medians; the shape of the highest order), ascending.
    """

    orders: Int[Array, " q"]
    eigenvalues: Complex[Array, "q N"]
    shapes: Complex[Array, "q p N"]
    valid: Bool[Array, "q N"]
    stable_frequency: Bool[Array, "q N"]
    stable_damping: Bool[Array, "q N"]
    stable_mac: Bool[Array, "q N"]
    stable: Bool[Array, "q N"]
    singular_values: Float[Array, " s"]
    frequencies: Float[Array, " k"]
    damping_ratios: Float[Array, " k"]
    mode_shapes: Complex[Array, "p k"]
    counts: Int[Array, " k"]


@eqx.filter_jit
def _poles(us, ys, sy, dt, horizon: int, orders: tuple[int, ...], k: int, start: int, n_shape: int):
    U, s = _observability_svd(us, ys, horizon)
    p = ys.shape[1]
    nmax = max(orders)

    # Every order in one vmapped call: the observability matrix of order N is the first N
    # columns of the largest; the others are zeroed, so the least-squares A is
    # blockdiag(A_N, 0) and the padding shows as eigenvalues at 0, dropped below.
    def one(N):
        keep_cols = jnp.arange(nmax) < N
        Gamma = U[:, :nmax] * jnp.where(keep_cols, jnp.sqrt(s[:nmax]), 0.0)[None, :]
        A = _lstsq_min_norm(Gamma[:-p], Gamma[p:])
        C = Gamma[:p]
        mu, V = _linalg.eig(A)
        keep = (jnp.abs(mu) > 1e-8) & (jnp.log(jnp.abs(mu)) / dt < 0)
        lam = jnp.log(jnp.where(keep, mu, 1.0)) / dt
        keep = keep & (lam.imag > 0)
        o = jnp.argsort(jnp.where(keep, jnp.abs(lam), jnp.inf))
        lam, V, keep = lam[o], V[:, o], keep[o]
        psi = ((C * sy[:, None]).astype(V.dtype) @ V)[start : start + n_shape]
        psi = psi / jnp.where(keep, lam, 1.0)[None, :] ** k
        big = jnp.take_along_axis(psi, jnp.argmax(jnp.abs(psi), axis=0)[None, :], axis=0)[0]
        psi = psi / jnp.where(jnp.abs(big) > 0, big, 1.0)[None, :]
        return jnp.where(keep, lam, jnp.nan), jnp.where(keep[None, :], psi, jnp.nan)

    lams, shapes = jax.vmap(one)(jnp.asarray(orders))
    return lams, shapes, s


@eqx.filter_jit
def _stability(lam, shapes, criteria: StabilityCriteria):
    w = jnp.abs(lam)
    z = -lam.real / w
    valid = jnp.isfinite(w) & (z > 0) & (z < criteria.max_damping)
    q = lam.shape[0]
    sf, sd, sm = (
        [jnp.zeros(lam.shape[1], bool)],
        [jnp.zeros(lam.shape[1], bool)],
        [jnp.zeros(lam.shape[1], bool)],
    )
    for o in range(1, q):
        w1, w0 = w[o], w[o - 1]
        df = jnp.abs(w1[:, None] - w0[None, :]) / w1[:, None]
        df = jnp.where(jnp.isfinite(df), df, jnp.inf)
        j = jnp.argmin(df, axis=1)
        dfn = jnp.min(df, axis=1)
        z0 = z[o - 1][j]
        dz = jnp.abs(z[o] - z0) / jnp.abs(z0)
        a1 = jnp.nan_to_num(shapes[o])
        a0 = jnp.nan_to_num(shapes[o - 1])[:, j]
        num = jnp.abs(jnp.sum(jnp.conj(a1) * a0, axis=0)) ** 2
        den = jnp.sum(jnp.abs(a1) ** 2, axis=0) * jnp.sum(jnp.abs(a0) ** 2, axis=0)
        mac = num / jnp.where(den > 0, den, 1.0)
        sf.append(dfn < criteria.frequency)
        sd.append(jnp.nan_to_num(dz, nan=jnp.inf) < criteria.damping)
        sm.append(mac > criteria.mac)
    sf, sd, sm = jnp.stack(sf), jnp.stack(sd), jnp.stack(sm)
    return valid, sf, sd, sm, valid & sf & sd & sm


def _cluster(orders, lam, shapes, stable, criteria: StabilityCriteria):
    lam, shapes, stable = np.asarray(lam), np.asarray(shapes), np.asarray(stable)
    o_idx, j_idx = np.nonzero(stable)
    if o_idx.size == 0:
        return np.zeros(0), np.zeros(0), np.zeros((shapes.shape[1], 0), complex), np.zeros(0, int)
    w = np.abs(lam[o_idx, j_idx])
    z = -lam[o_idx, j_idx].real / w
    order = np.argsort(w)
    clusters: list[list[int]] = []
    for t in order:
        if clusters:
            c = clusters[-1]
            wc = np.median(w[c])
            ref = shapes[o_idx[c[-1]], :, j_idx[c[-1]]]
            mac = float(
                np.asarray(_mac(ref[:, None], shapes[o_idx[t], :, j_idx[t]][:, None]))[0, 0]
            )
            if abs(w[t] - wc) / wc < criteria.cluster_frequency and mac > criteria.mac:
                clusters[-1].append(t)
                continue
        clusters.append([t])
    need = max(2, int(np.ceil(criteria.min_fraction * len(orders))))
    out = []
    for c in clusters:
        n_orders = len(set(o_idx[c].tolist()))
        if n_orders < need:
            continue
        top = max(c, key=lambda t: o_idx[t])
        out.append((np.median(w[c]), np.median(z[c]), shapes[o_idx[top], :, j_idx[top]], n_orders))
    if not out:
        return np.zeros(0), np.zeros(0), np.zeros((shapes.shape[1], 0), complex), np.zeros(0, int)
    f, d, sh, cnt = zip(*out, strict=True)
    return np.array(f), np.array(d), np.stack(sh, axis=1), np.array(cnt)


def stabilisation_diagram(
    record,
    orders,
    identifier: Subspace | None = None,
    criteria: StabilityCriteria | None = None,
) -> StabilisationDiagram:
    r"""Identify at every order in `orders` from one SVD of the projected Hankel block,
    mark the poles stable between consecutive orders, and select the physical modes.

    A pole at order $N_o$ is stable when the nearest pole (in natural frequency) at the
    previous order of the list differs by less than `criteria.frequency` in frequency,
    `criteria.damping` (relative) in damping ratio, and has a MAC above `criteria.mac`;
    only poles with $0 < \zeta <$ `criteria.max_damping` count. Stable poles are then
    clustered in frequency (and MAC), and clusters spanning at least
    `criteria.min_fraction` of the orders are the physical modes.

    **Arguments:** `record` (a `TimeRecord` with inputs `f`); `orders` (increasing even
    state dimensions, e.g. `range(2, 41, 2)`); `identifier` (a `Subspace` whose `horizon`
    and `outputs` are used; default `Subspace()`); `criteria` (a `StabilityCriteria`).

    **Returns:** a `StabilisationDiagram`.
    """
    ident = Subspace() if identifier is None else identifier
    criteria = StabilityCriteria() if criteria is None else criteria
    orders = tuple(int(o) for o in orders)
    if len(orders) < 2 or any(b <= a for a, b in zip(orders, orders[1:], strict=False)):
        raise ValueError(f"`orders` must hold at least two increasing orders, got {orders}.")
    rec = ident._check(record)
    quantities = ident._outputs(rec)
    y = jnp.concatenate([getattr(rec, q) for q in quantities], axis=1)
    p = y.shape[1]
    i = ident._horizon(max(orders), p, rec.m, rec.f.shape[1])
    if i * p < max(orders) + p:
        raise ValueError(
            f"`horizon` = {i} block rows of {p} outputs cannot hold order {max(orders)}: use "
            f"horizon >= {int(np.ceil(max(orders) / p)) + 1}."
        )
    if rec.m - 2 * i + 1 < 2 * i * (rec.f.shape[1] + p):
        raise ValueError(
            f"The record has {rec.m} samples, too few for order {max(orders)} (horizon {i})."
        )
    us, ys, _, sy = _unit_rms(rec.f, y)
    q0 = quantities[-1]
    k, start = _DERIVATIVE[q0], quantities.index(q0) * rec.n
    dt = rec.t[1] - rec.t[0]
    lam, shapes, s = _poles(us, ys, sy, dt, i, orders, k, start, rec.n)
    valid, sf, sd, sm, stable = _stability(lam, shapes, criteria)
    f, d, sh, cnt = _cluster(orders, lam, shapes, stable, criteria)
    return StabilisationDiagram(
        orders=jnp.asarray(orders),
        eigenvalues=lam,
        shapes=shapes,
        valid=valid,
        stable_frequency=sf,
        stable_damping=sd,
        stable_mac=sm,
        stable=stable,
        singular_values=s,
        frequencies=jnp.asarray(f),
        damping_ratios=jnp.asarray(d),
        mode_shapes=jnp.asarray(sh),
        counts=jnp.asarray(cnt, dtype=int),
    )
