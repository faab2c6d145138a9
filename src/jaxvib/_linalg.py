"""The LAPACK-backed linear algebra of the identifiers, batched one matrix at a time.

jaxlib 0.10's batched LAPACK kernels split a batch over XLA's intra-op thread pool and
block a pool thread while they wait; two such kernels running at once (two independent
`identify` calls in one `jax.vmap`, or programs on two host devices) can take every thread
of a small pool and deadlock (seen on 2 cores with batches of 8 or more). Under `vmap`
these wrappers loop over the batch with `lax.map` instead, so each LAPACK call sees one
matrix and runs on its calling thread. Only on CPU: `lax.platform_dependent` picks the
branch when the program is lowered, so on a GPU (or any other backend) the batch goes to
the backend's own batched solver (cuSOLVER), as plain `jax.vmap` would. Derivatives go
through the plain functions (`custom_jvp`), so `grad` and `jvp` are unchanged.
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
        out = jax.lax.platform_dependent(
            *args,
            cpu=lambda *a: jax.lax.map(lambda xs: seq(*xs), a),
            default=lambda *a: jax.vmap(fn)(*a),
        )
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
solve_upper = _one_at_a_time(lambda a, b: jax.scipy.linalg.solve_triangular(a, b, lower=False))
qr = _one_at_a_time(lambda a: tuple(jnp.linalg.qr(a, mode="reduced")))
qr_complete = _one_at_a_time(lambda a: tuple(jnp.linalg.qr(a, mode="complete")))
eig = _one_at_a_time(lambda a: tuple(jnp.linalg.eig(a)))
cholesky = _one_at_a_time(jnp.linalg.cholesky)


def lazy_cond(pred, true_fn, false_fn, *operands):
    """`lax.cond(pred, true_fn, false_fn, *operands)` that stays a branch under `vmap`.

    `jax.vmap` turns a `lax.cond` with a batched predicate into a `select` that computes
    both branches for every element. Here a batch computes `false_fn` for all elements and
    `true_fn` only if some element needs it (then each element takes its own branch, so an
    element's result never depends on the rest of its batch). Meant for a cheap common
    branch (`false_fn`) and an expensive rare one. Derivatives go through `lax.cond`."""

    def plain(p, *ops):
        return jax.lax.cond(p, true_fn, false_fn, *ops)

    @custom_vmap
    def branch(p, *ops):
        return plain(p, *ops)

    @branch.def_vmap
    def _rule(axis_size, in_batched, p, *ops):
        args = [
            a if b else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a))
            for a, b in zip((p, *ops), in_batched, strict=True)
        ]
        p, ops = args[0], args[1:]
        cheap = jax.vmap(false_fn)(*ops)

        def mixed(cheap):
            rare = jax.vmap(true_fn)(*ops)
            pick = lambda t, f: jnp.where(p.reshape(p.shape + (1,) * (t.ndim - 1)), t, f)
            return jax.tree_util.tree_map(pick, rare, cheap)

        out = jax.lax.cond(jnp.any(p), mixed, lambda c: c, cheap)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    @jax.custom_jvp
    def wrapped(p, *ops):
        return branch(p, *ops)

    @wrapped.defjvp
    def _jvp(primals, tangents):
        return jax.jvp(plain, primals, tangents)

    return wrapped(pred, *operands)


def cond(a):
    """2-norm condition number (largest over smallest singular value)."""
    s = svdvals(a)
    return s[0] / s[-1]


# Eigenvectors with derivatives (valid for distinct eigenvalues, as identified systems have
# generically): the subspace identifier's physical form differentiates through them.
eig_distinct = _one_at_a_time(
    lambda a: tuple(
        jax.lax.linalg.eig(a, compute_left_eigenvectors=False, enable_eigvec_derivs=True)
    )
)
solve_lower = _one_at_a_time(lambda L, b: jax.scipy.linalg.solve_triangular(L, b, lower=True))


def _expm(a, max_squarings=16):
    return jax.scipy.linalg.expm(a, max_squarings=max_squarings)


# The Pade step of `expm` is an LU solve (getrf); `max_squarings` is static.
expm = _one_at_a_time(_expm)
expm_wide = _one_at_a_time(lambda a: _expm(a, max_squarings=64))
solve_upper_t = _one_at_a_time(
    lambda L, b: jax.scipy.linalg.solve_triangular(L, b, lower=True, trans="T")
)
