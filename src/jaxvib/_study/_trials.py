r"""One Monte Carlo trial, three ways to draw it, and the sharded, vmapped chunk of trials.

- `explicit`: noise is added to every sample of the record and the identifier runs on the
  full noisy record (the reference).
- `gram`: the same noisy record (same random numbers), compressed to a q x q square root
  of its Gram matrix $D^T W D$ before identification: the same estimate, from a q-row
  regression.
- `wishart`: exact sampling of the Gram matrix itself. With $D_0 = QR$ (thin QR of the
  noise-free data over the kept samples, $m' \times q$) and noise $E = N\Sigma^{1/2}$ with
  iid standard normal N, write $N = Q A + Q_\perp B$: A (q x q) and B ((m'-q) x q) are
  independent iid standard normal, so
  $G = (D_0 + E)^T(D_0 + E) = (R + A\Sigma^{1/2})^T (R + A\Sigma^{1/2})
  + \Sigma^{1/2} B^T B \Sigma^{1/2}$. Only the k noisy columns (nonzero $\Sigma$) matter:
  A needs q k normals, and the k x k block of $B^T B \sim \mathrm{Wishart}_{m'-q}(I_k)$ is
  drawn by Bartlett's decomposition $L L^T$ (k chi-squares, k(k-1)/2 normals). The
  (q + k) x q matrix $Y = [R + A\Sigma^{1/2};\ L^T\Sigma^{1/2}]$ (noisy columns filled)
  has $Y^T Y = G$ exactly: O(q k) random numbers per trial instead of O(m k), and the
  identifier runs unchanged on the rows of Y.
"""

import dataclasses
import functools
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P, SingleDeviceSharding

from .. import _linalg
from .._identify import identify
from .._solution import RESULTS, code
from ._prepare import Compressed, Point, layout, stack, unstack

METHODS = ("explicit", "gram", "wishart")


def bartlett(key, q: int, dof) -> jax.Array:
    r"""Lower-triangular L with $L L^T \sim \mathrm{Wishart}_{dof}(I_q)$ (needs dof >= q):
    chi-square diagonal, q(q-1)/2 standard normals below it."""
    k1, k2 = jax.random.split(key)
    chi2 = 2.0 * jax.random.gamma(k1, (dof - jnp.arange(q, dtype=jnp.float64)) / 2.0)
    rows, cols = np.tril_indices(q, -1)
    below = jax.random.normal(k2, (rows.size,), jnp.float64)
    return jnp.zeros((q, q)).at[rows, cols].set(below) + jnp.diag(jnp.sqrt(chi2))


def wishart_root(c: Compressed, key) -> jax.Array:
    """A (q + k) x q matrix whose Gram matrix is an exact draw of the noisy data's Gram
    matrix.

    Only the k noisy columns (sigma > 0) carry random numbers: q k normals for the
    projection onto the data's column space and a k x k Bartlett factor (k(k-1)/2 normals
    and k chi-squares) for the rest."""
    q = c.R.shape[0]
    cols = np.asarray(c.noisy, dtype=int)
    k = cols.size
    k1, k2 = jax.random.split(key)
    sig = c.sigma[cols]
    top = _into_columns(c.R, jax.random.normal(k1, (q, k), jnp.float64) * sig[None, :], cols)
    if c.small_dof is None:  # dof = rows - q >= k (a traced number: one compilation per shape)
        low = bartlett(k2, k, c.rows - q).T
    else:  # singular Wishart: draw its dof x k factor directly
        low = jax.random.normal(k2, (c.small_dof, k), jnp.float64)
    bottom = _into_columns(jnp.zeros((low.shape[0], q)), low * sig[None, :], cols)
    # (q + k) x q; the identifier's own QR reduces it (one QR per trial).
    return jnp.concatenate([top, bottom])


def _into_columns(base, values, cols: np.ndarray):
    """`base` with `values` added to its columns `cols` (static), by contiguous slices."""
    start = 0
    for run in np.split(cols, np.flatnonzero(np.diff(cols) != 1) + 1):
        if run.size:
            w = run.size
            base = base.at[:, run[0] : run[0] + w].add(values[:, start : start + w])
            start += w
    return base


def gram_root(record) -> jax.Array:
    """q x q square root of the weighted Gram matrix of a record's raw columns."""
    D = stack(record, layout(record))
    if record.weights is not None:
        D = D * jnp.sqrt(record.weights)[:, None]
    lam, V = _linalg.eigh(D.T @ D)
    return jnp.sqrt(jnp.clip(lam, 0.0))[:, None] * V.T


def _data(point: Point, method: str, key):
    # One record: its noise is drawn from the trial's key itself (easy to reproduce).
    keys = [key] if len(point.records) == 1 else list(jax.random.split(key, len(point.records)))
    if method == "wishart":
        recs = [
            unstack(wishart_root(c, k), c.layout, c.B, c.rows)
            for c, k in zip(point.compressed, keys, strict=True)
        ]
    else:
        recs = [point.noise(r, key=k) for r, k in zip(point.records, keys, strict=True)]
        if method == "gram":
            recs = [unstack(gram_root(r), layout(r), r.B, _total(r)) for r in recs]
    return recs[0] if len(recs) == 1 else recs


def _total(record):
    return record.m if record.weights is None else jnp.sum(record.weights)


def _without_time_order(identifier):
    """The identifier for compressed rows, which have no time order: the residual
    whiteness test (FitChecks.lags) is switched off; every other check depends on the
    Gram matrix only."""
    checks = getattr(identifier, "checks", None)
    if checks is None or checks.lags == 0:
        return identifier
    return eqx.tree_at(lambda i: i.checks, identifier, dataclasses.replace(checks, lags=0))


def trial(point: Point, method: str, key) -> dict:
    """Identify one noisy draw; never raises (throw=False): failures are result codes."""
    data = _data(point, method, key)
    identifier = point.identifier if method == "explicit" else _without_time_order(point.identifier)
    sol = identify(data, identifier, throw=False)
    result = sol.result
    if method != "explicit":
        # Compressed records have few rows; the sample count that matters is the original.
        result = RESULTS.where(
            point.n_samples >= point.min_samples, result, RESULTS.not_enough_samples
        )
    est = point.identifier.estimates(sol)
    if set(est) != set(point.truth):
        raise TypeError(
            f"{type(point.identifier).__name__}.estimates gives {sorted(est)} but .truth gives "
            f"{sorted(point.truth)}: they must name the same quantities."
        )
    errors = {
        nm: jnp.linalg.norm(est[nm] - point.truth[nm]) / jnp.linalg.norm(point.truth[nm])
        for nm in point.truth
    }
    return {
        "eigenvalues": sol.model.eigenvalues(),
        "estimates": est,
        "errors": errors,
        "result": code(result),
        "rank": sol.stats.get("rank", jnp.asarray(-1)),
        "condition_number": sol.stats.get("condition_number", jnp.asarray(jnp.nan)),
    }


class _Static:
    """The non-array part of a Point, hashable, as a static argument of `jax.jit`."""

    def __init__(self, tree):
        self.leaves, self.treedef = jax.tree_util.tree_flatten(tree)
        self._key = (self.treedef, tuple(self.leaves))

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, _Static) and self._key == other._key


def _block(dynamic, static: _Static, method: str, key, offset, block: int):
    point = eqx.combine(dynamic, jax.tree_util.tree_unflatten(static.treedef, static.leaves))
    idx = offset + jnp.arange(block)
    return jax.vmap(lambda i: trial(point, method, jax.random.fold_in(key, i)))(idx)


_AXIS = "trials"


@functools.partial(jax.jit, static_argnames=("static", "method", "block"))
def _local(dynamic, static: _Static, method: str, key, offset, block: int):
    return _block(dynamic, static, method, key, offset, block)


@functools.partial(jax.jit, static_argnames=("static", "method", "block", "mesh"))
def _local_devices(dynamic, static: _Static, method: str, key, offsets, block: int, mesh):
    """`_local` on every device of `mesh` at once: one SPMD program (compiled once, not
    once per device); device j runs the block of trials offsets[j], ..., offsets[j] +
    block - 1, and the results are concatenated along the first axis."""

    def body(dyn, k, off):
        return _block(dyn, static, method, k, off[0], block)

    # check_vma=False: lineax's structure checks reject shard_map's varying-axis types;
    # nothing here communicates between devices.
    return jax.shard_map(
        body, mesh=mesh, in_specs=(P(), P(), P(_AXIS)), out_specs=P(_AXIS), check_vma=False
    )(dynamic, key, offsets)


# Compiled block programs of this process, by (settings, shapes, block, devices): every
# study, warm-up or grid point with the same settings reuses them.
_PROGRAMS: dict = {}


def _spec(x, sharding):
    return jax.ShapeDtypeStruct(jnp.shape(x), x.dtype, sharding=sharding)


class Runner:
    """Trials of one prepared Point: one compiled block program for this process's
    devices, dispatched.

    Trial i draws from `fold_in(key, i)`. A chunk of trials is cut into blocks of
    `block` consecutive trials; round r gives block `r * G + g` to the g-th of the G
    devices (all devices of all processes, in process order), all dispatched at once, so
    the devices work in parallel; the last round is padded (the extra trials are computed
    and dropped), so every call runs the same program whatever the number of trials.
    Each process runs the blocks of its own devices; with several processes
    (`jax.distributed`) the results are gathered to every process (`process_allgather`).
    Every trial's arithmetic is the same whatever the devices.

    With several local devices (CPU host devices, several GPUs) the program is one
    `shard_map` over them: compiled once for all of them (before session 14: once per
    device, which doubled the compile time on two host devices: for the reference study's
    Wishart program, blocks of 128, 16.6 s of CPU time against 33.9 s for the two
    per-device programs, same process, load average ~15). Each device runs the
    one-trial-per-LAPACK-call program of `_linalg`, so no batched LAPACK kernel splits its
    work over XLA's thread pool (the stall `_runtime` describes); nothing in the program
    communicates between devices."""

    def __init__(self, point: Point, method: str, key, block: int, devices):
        dynamic, static = eqx.partition(point, eqx.is_array)
        self.static, self.method, self.block = _Static(static), method, int(block)
        self.devices = sorted(devices, key=lambda d: (d.process_index, d.id))
        me = jax.process_index()
        self.local = [d for d in self.devices if d.process_index == me]
        if not self.local:
            raise ValueError("`devices` holds none of this process's devices.")
        self.processes = len({d.process_index for d in self.devices})
        self.mesh = Mesh(np.asarray(self.local), (_AXIS,)) if len(self.local) > 1 else None
        self._dynamic, self._key = dynamic, key
        self._args = None
        self.compile_seconds = 0.0
        self.compiled = 0  # programs compiled by this Runner (not found in _PROGRAMS)

    def _cache_key(self):
        leaves, treedef = jax.tree_util.tree_flatten(self._dynamic)
        avals = tuple((jnp.shape(x), str(x.dtype)) for x in leaves)
        return (
            self.static,
            self.method,
            self.block,
            treedef,
            avals,
            str(self._key.dtype),
            tuple(self.local),
        )

    def _shardings(self):
        if self.mesh is None:
            one = SingleDeviceSharding(self.local[0])
            return one, one
        return NamedSharding(self.mesh, P()), NamedSharding(self.mesh, P(_AXIS))

    def compile(self) -> None:
        """Compile the block program of this process's devices unless compiled (timed)."""
        ck = self._cache_key()
        rep, split = self._shardings()
        if ck not in _PROGRAMS:
            t0 = time.perf_counter()
            dyn = jax.tree_util.tree_map(lambda x: _spec(x, rep), self._dynamic)
            key = _spec(self._key, rep)
            if self.mesh is None:
                off = jax.ShapeDtypeStruct((), jnp.int64, sharding=rep)
                low = _local.lower(dyn, self.static, self.method, key, off, self.block)
            else:
                off = jax.ShapeDtypeStruct((len(self.local),), jnp.int64, sharding=split)
                low = _local_devices.lower(
                    dyn, self.static, self.method, key, off, self.block, self.mesh
                )
            _PROGRAMS[ck] = low.compile()
            self.compiled += 1
            self.compile_seconds += time.perf_counter() - t0
        if self._args is None:
            self._args = (jax.device_put(self._dynamic, rep), jax.device_put(self._key, rep))

    def run(self, start: int, n: int) -> dict:
        """Trials start, ..., start + n - 1, flattened to numpy arrays (host side)."""
        self.compile()
        G, b, L = len(self.devices), self.block, len(self.local)
        rounds = -(-n // (G * b))
        first = self.devices.index(self.local[0])  # this process's devices are contiguous
        exe = _PROGRAMS[self._cache_key()]
        dyn, key = self._args
        _, split = self._shardings()
        outs = []
        for r in range(rounds):
            offs = start + (r * G + first + np.arange(L, dtype=np.int64)) * b
            off = jax.device_put(offs[0] if self.mesh is None else offs, split)
            outs.append(exe(dyn, key, off))  # dispatched; all rounds run before the copy
        # (rounds, local devices, block, ...) on each process
        flat = jax.tree_util.tree_map(
            lambda *xs: np.stack([np.asarray(x) for x in xs]).reshape(
                rounds, L, b, *xs[0].shape[1:]
            ),
            *outs,
        )
        if self.processes > 1:
            from jax.experimental import multihost_utils

            flat = multihost_utils.process_allgather(flat)  # (processes, rounds, local, ...)
            flat = jax.tree_util.tree_map(
                lambda x: np.swapaxes(np.asarray(x), 0, 1).reshape(rounds, G, *x.shape[3:]),
                flat,
            )
        return jax.tree_util.tree_map(
            lambda x: np.asarray(x).reshape(rounds * G * b, *x.shape[3:])[:n], flat
        )
