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
  + \Sigma^{1/2} B^T B \Sigma^{1/2}$ with $B^T B \sim \mathrm{Wishart}_{m'-q}(I)$, drawn by
  Bartlett's decomposition $B^T B = L L^T$. The 2q x q matrix
  $Y = [R + A\Sigma^{1/2};\ L^T\Sigma^{1/2}]$ has $Y^T Y = G$ exactly (and so has the R of
  its QR, q x q): O(q^2) random numbers per trial instead of O(m q).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.sharding import NamedSharding, PartitionSpec

from .._identify import ConfigurationSpace, identify
from .._solution import RESULTS
from ._settings import Compressed, Point, estimated_matrices, layout, stack, unstack

METHODS = ("explicit", "gram", "wishart")


def bartlett(key, q: int, dof: int) -> jax.Array:
    """Lower-triangular L with $L L^T \\sim \\mathrm{Wishart}_{dof}(I_q)$ (needs dof >= q)."""
    k1, k2 = jax.random.split(key)
    chi2 = 2.0 * jax.random.gamma(k1, (dof - jnp.arange(q, dtype=jnp.float64)) / 2.0)
    below = jnp.tril(jax.random.normal(k2, (q, q), jnp.float64), -1)
    return below + jnp.diag(jnp.sqrt(chi2))


def wishart_root(c: Compressed, key) -> jax.Array:
    """A q x q matrix whose Gram matrix is an exact draw of the noisy data's Gram matrix."""
    q = c.R.shape[0]
    k1, k2 = jax.random.split(key)
    top = c.R + jax.random.normal(k1, (q, q), jnp.float64) * c.sigma[None, :]
    if c.small_dof is None:  # dof = rows - q >= q (a traced number: one compilation per shape)
        bottom = bartlett(k2, q, c.rows - q).T * c.sigma[None, :]
    else:  # singular Wishart: draw its dof x q factor directly
        bottom = jax.random.normal(k2, (c.small_dof, q), jnp.float64) * c.sigma[None, :]
    # Reduce to q rows (R of a QR: same Gram matrix): a smaller regression per trial.
    return jnp.linalg.qr(jnp.concatenate([top, bottom]), mode="r")


def gram_root(record) -> jax.Array:
    """q x q square root of the weighted Gram matrix of a record's raw columns."""
    D = stack(record, layout(record))
    if record.weights is not None:
        D = D * jnp.sqrt(record.weights)[:, None]
    lam, V = jnp.linalg.eigh(D.T @ D)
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
        need = sol.stats["unknowns"]
        if isinstance(point.identifier, ConfigurationSpace) and point.identifier.symmetric:
            need = need / point.records[0].n
        result = RESULTS.where(point.n_samples >= need, result, RESULTS.not_enough_samples)
    est = estimated_matrices(sol.model, tuple(point.truth))
    errors = {
        nm: jnp.linalg.norm(est[nm] - point.truth[nm]) / jnp.linalg.norm(point.truth[nm])
        for nm in point.truth
    }
    return {
        "eigenvalues": sol.model.eigenvalues(),
        "estimates": est,
        "errors": errors,
        "result": result._value,
        "rank": sol.stats["rank"],
        "condition_number": sol.stats["condition_number"],
    }


@eqx.filter_jit
def _local(point: Point, method: str, key, idx):
    return jax.vmap(lambda i: trial(point, method, jax.random.fold_in(key, i)))(idx)


def run_chunk(point: Point, method: str, key, idx):
    """Trials `idx` (trial i draws from `fold_in(key, i)`), vmapped and jitted.

    `idx` may be sharded (a `NamedSharding` over a 1-D mesh of devices): each device then
    runs the same compiled program on its own shard (dispatched asynchronously, so the
    devices work at once) and the outputs are assembled into arrays with the same
    sharding. Per-shard execution keeps every trial's arithmetic independent of how many
    devices there are, and works with any identifier (the LAPACK calls inside need no
    partitioning rules)."""
    shards = idx.addressable_shards
    if len(shards) == 1:
        return _local(point, method, key, idx)
    outs = [
        _local(jax.device_put(point, s.device), method, jax.device_put(key, s.device), s.data)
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
