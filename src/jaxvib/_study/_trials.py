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

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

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
            unstack(wishart_root(c, k), c.layout, c.B)
            for c, k in zip(point.compressed, keys, strict=True)
        ]
    else:
        recs = [point.noise(r, key=k) for r, k in zip(point.records, keys, strict=True)]
        if method == "gram":
            recs = [unstack(gram_root(r), layout(r), r.B) for r in recs]
    return recs[0] if len(recs) == 1 else recs


def trial(point: Point, method: str, key) -> dict:
    """Identify one noisy draw; never raises (throw=False): failures are result codes."""
    data = _data(point, method, key)
    sol = identify(data, point.identifier, throw=False)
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


@functools.partial(jax.jit, static_argnames=("static", "method"))
def _local(dynamic, static: _Static, method: str, key, idx):
    point = eqx.combine(dynamic, jax.tree_util.tree_unflatten(static.treedef, static.leaves))
    return jax.vmap(lambda i: trial(point, method, jax.random.fold_in(key, i)))(idx)


def run_chunk(point: Point, method: str, key, idx):
    """Trials `idx` (trial i draws from `fold_in(key, i)`), vmapped and jitted.

    `idx` may be sharded (a `NamedSharding` over a 1-D mesh of devices): each device then
    runs the same single-device program on its own shard, all dispatched asynchronously
    (so the devices work at once), and the outputs are assembled into arrays with the same
    sharding, so every trial's arithmetic is independent of how many devices there are.
    (One `shard_map` program would be the textbook form, but lineax's structure checks
    reject shard_map's varying-axis types, and per-device programs need no partitioning
    rules for the LAPACK calls inside.)"""
    dynamic, static = eqx.partition(point, eqx.is_array)
    static = _Static(static)
    shards = idx.addressable_shards
    if len(shards) == 1:
        return _local(dynamic, static, method, key, idx)
    outs = [
        _local(
            jax.device_put(dynamic, s.device), static, method, jax.device_put(key, s.device), s.data
        )
        for s in shards
    ]
    leaves = [jax.tree_util.tree_leaves(o) for o in outs]
    treedef = jax.tree_util.tree_structure(outs[0])
    n = idx.shape[0]
    glued = []
    for parts in zip(*leaves, strict=True):
        shape = (n,) + parts[0].shape[1:]
        spec = PartitionSpec(*idx.sharding.spec, *([None] * (len(shape) - 1)))
        sharding = NamedSharding(idx.sharding.mesh, spec)
        glued.append(jax.make_array_from_single_device_arrays(shape, sharding, list(parts)))
    return jax.tree_util.tree_unflatten(treedef, glued)
