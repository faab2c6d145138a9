"""The LAPACK-backed linear algebra of the identifiers, batched one matrix at a time.

jaxlib 0.10's batched LAPACK kernels split a batch over XLA's intra-op thread pool and
block a pool thread while they wait; two such kernels running at once (two independent
`identify` calls in one `jax.vmap`, or programs on two host devices) can take every thread
of a small pool and deadlock (seen on 2 cores with batches of 8 or more). Under `vmap`
these wrappers loop over the batch with `lax.map` instead, so each LAPACK call sees one
matrix and runs on its calling thread. Derivatives go through the plain functions
(`custom_jvp`), so `grad` and `jvp` are unchanged.
"""

import jax
import jax.numpy as jnp
import jax.scipy.linalg
from jax.custom_batching import custom_vmap


def _one_at_a_time(fn):
    @custom_vmap
    def seq(*args):
        return fn(*args)

    @seq.def_vmap
    def _rule(axis_size, in_batched, *args):
        args = tuple(
            a if b else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a))
            for a, b in zip(args, in_batched, strict=True)
        )
        out = jax.lax.map(lambda xs: seq(*xs), args)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    @jax.custom_jvp
    def wrapped(*args):
        return seq(*args)

    @wrapped.defjvp
    def _jvp(primals, tangents):
        return jax.jvp(fn, primals, tangents)

    wrapped.__doc__ = fn.__doc__
    return wrapped


qr_r = _one_at_a_time(lambda a: jnp.linalg.qr(a, mode="r"))
svd = _one_at_a_time(lambda a: tuple(jnp.linalg.svd(a, full_matrices=False)))
svdvals = _one_at_a_time(lambda a: jnp.linalg.svd(a, full_matrices=False, compute_uv=False))
solve = _one_at_a_time(jnp.linalg.solve)
eigvals = _one_at_a_time(jnp.linalg.eigvals)
eigh = _one_at_a_time(lambda a: tuple(jnp.linalg.eigh(a)))
qr = _one_at_a_time(lambda a: tuple(jnp.linalg.qr(a, mode="reduced")))
eig = _one_at_a_time(lambda a: tuple(jnp.linalg.eig(a)))
cholesky = _one_at_a_time(jnp.linalg.cholesky)


def cond(a):
    """2-norm condition number (largest over smallest singular value)."""
    s = svdvals(a)
    return s[0] / s[-1]


solve_lower = _one_at_a_time(lambda L, b: jax.scipy.linalg.solve_triangular(L, b, lower=True))
solve_upper_t = _one_at_a_time(
    lambda L, b: jax.scipy.linalg.solve_triangular(L, b, lower=True, trans="T")
)
