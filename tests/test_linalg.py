"""`_linalg`: one matrix at a time under vmap on CPU only; the same values as jnp.linalg."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxvib  # noqa: F401  (float64)
from jaxvib import _linalg

A = jax.random.normal(jax.random.key(0), (5, 6, 4))


def test_batched_values_match_jnp_linalg():
    np.testing.assert_allclose(
        jax.jit(jax.vmap(_linalg.svdvals))(A), jnp.linalg.svd(A, compute_uv=False), rtol=1e-13
    )
    R = jax.jit(jax.vmap(_linalg.qr_r))(A)
    np.testing.assert_allclose(jnp.abs(R), jnp.abs(jnp.linalg.qr(A, mode="r")), atol=1e-13)


def _lowered(platform: str) -> str:
    fn = jax.jit(jax.vmap(_linalg.svdvals))
    return fn.trace(A).lower(lowering_platforms=(platform,)).as_text()


def test_one_matrix_at_a_time_only_on_cpu():
    # CPU: a loop over the batch (jaxlib's batched LAPACK kernels can deadlock there);
    # GPU: the backend's batched solver, no loop.
    assert "stablehlo.while" in _lowered("cpu")
    assert "stablehlo.while" not in _lowered("cuda")


def test_gradients_pass_through():
    g = jax.grad(lambda A: jnp.sum(jax.vmap(_linalg.svdvals)(A)))(A)
    g0 = jax.grad(lambda A: jnp.sum(jnp.linalg.svd(A, compute_uv=False)))(A)
    np.testing.assert_allclose(g, g0, rtol=1e-10)


def test_cond_takes_each_elements_branch_and_ignores_the_rest_of_the_batch():
    from jaxvib import _lstsq

    rng = np.random.default_rng(0)
    Z = rng.standard_normal((4, 40, 5))
    Z[1, :, 4] = Z[1, :, 3]  # one rank-deficient problem in the batch
    U = jnp.asarray(rng.standard_normal((40, 2)))
    batched = jax.jit(jax.vmap(lambda z: _lstsq.solve(z, U)))
    sols = batched(jnp.asarray(Z))
    np.testing.assert_array_equal(sols.rank, [5, 4, 5, 5])
    for i in range(4):  # the minimum-norm solution where deficient, else the exact solve
        ref = np.linalg.lstsq(Z[i], np.asarray(U), rcond=None)[0]
        np.testing.assert_allclose(sols.P[i], ref, rtol=1e-12, atol=1e-13)
    # A full-rank element's result does not depend on its batch companions.
    full = batched(jnp.asarray(Z[[0, 2, 3]]))
    np.testing.assert_array_equal(full.P, sols.P[jnp.array([0, 2, 3])])
    # Derivatives go through lax.cond.
    g = jax.grad(lambda z: jnp.sum(_lstsq.solve(z, U).P))(jnp.asarray(Z[0]))
    eps = 1e-6
    dz = np.zeros_like(Z[0])
    dz[3, 2] = eps
    fd = (
        jnp.sum(_lstsq.solve(jnp.asarray(Z[0] + dz), U).P)
        - jnp.sum(_lstsq.solve(jnp.asarray(Z[0] - dz), U).P)
    ) / (2 * eps)
    np.testing.assert_allclose(g[3, 2], fd, rtol=1e-6)


# --- derivative rules: JAX's derivatives, one matrix at a time ---------------------------

_K = jax.random.split(jax.random.key(1), 3)
_SQ = jax.random.normal(_K[0], (3, 4, 4)) + 4 * jnp.eye(4)[None]
_TALL = jax.random.normal(_K[1], (3, 6, 4))
_RHS = jax.random.normal(_K[2], (3, 4, 2))
_SPD = _SQ @ jnp.swapaxes(_SQ, -1, -2)
_tri = jax.scipy.linalg.solve_triangular
_CASES = {  # wrapper, JAX's function, batched arguments
    "solve": (_linalg.solve, jnp.linalg.solve, (_SQ, _RHS)),
    "solve_upper": (_linalg.solve_upper, lambda a, b: _tri(a, b, lower=False), (_SQ, _RHS)),
    "solve_lower": (_linalg.solve_lower, lambda a, b: _tri(a, b, lower=True), (_SQ, _RHS)),
    "solve_upper_t": (
        _linalg.solve_upper_t,
        lambda a, b: _tri(a, b, lower=True, trans="T"),
        (_SQ, _RHS[..., 0]),
    ),
    "cholesky": (_linalg.cholesky, jnp.linalg.cholesky, (_SPD,)),
    "eigh": (_linalg.eigh, lambda a: tuple(jnp.linalg.eigh(a)), (_SPD,)),
    "eigvals": (
        lambda a: jnp.sort_complex(_linalg.eigvals(a)),
        lambda a: jnp.sort_complex(jnp.linalg.eigvals(a)),
        (_SQ,),
    ),
    "eig_distinct": (
        _linalg.eig_distinct,
        lambda a: tuple(
            jax.lax.linalg.eig(a, compute_left_eigenvectors=False, enable_eigvec_derivs=True)
        ),
        (_SQ,),
    ),
    "svd": (_linalg.svd, lambda a: tuple(jnp.linalg.svd(a, full_matrices=False)), (_TALL,)),
    "svd_wide": (
        _linalg.svd,
        lambda a: tuple(jnp.linalg.svd(a, full_matrices=False)),
        (jnp.swapaxes(_TALL, -1, -2),),
    ),
    "svdvals": (_linalg.svdvals, lambda a: jnp.linalg.svd(a, compute_uv=False), (_TALL,)),
    "qr": (_linalg.qr, lambda a: tuple(jnp.linalg.qr(a)), (_TALL,)),
    "qr_r": (_linalg.qr_r, lambda a: jnp.linalg.qr(a, mode="r"), (_TALL,)),
    "expm": (_linalg.expm, jax.scipy.linalg.expm, (0.7 * _SQ,)),
    "expm_wide": (_linalg.expm_wide, jax.scipy.linalg.expm, (40.0 * _SQ,)),
}


def _rel(a, b):
    leaves = zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True)
    return max(float(jnp.max(jnp.abs(x - y)) / jnp.max(jnp.abs(y))) for x, y in leaves)


def _lapack_ranks(fn, *args) -> list[int]:
    """Array ranks of the LAPACK custom calls in fn's CPU program (3+: a batched call)."""
    text = jax.jit(fn).trace(*args).lower(lowering_platforms=("cpu",)).as_text()
    ranks = []
    for line in text.splitlines():
        if "custom_call @lapack" in line:
            shapes = re.findall(r"tensor<((?:\d+x)*)[a-z]", line)
            ranks.append(max(s.count("x") for s in shapes))
    return ranks


@pytest.mark.parametrize("name", list(_CASES))
def test_derivatives_match_jax_and_stay_one_matrix_at_a_time(name):
    # Forward mode under vmap (OutputError's sensitivities) and reverse mode equal JAX's own
    # rules to rounding, and neither program holds a batched LAPACK call (the stall); every
    # case's reverse mode is traced (the tangent maps are transposable).
    f, ref, args = _CASES[name]
    tangents = tuple(jax.random.normal(jax.random.key(7), a.shape) for a in args)
    jvp = lambda g: jax.vmap(lambda *z: jax.jvp(g, z[: len(args)], z[len(args) :]))
    out, tan = jvp(f)(*args, *tangents)
    out0, tan0 = jvp(ref)(*args, *tangents)
    tol = 1e-10 if name == "expm_wide" else 1e-12  # |exp(A)| ~ 1e88: 6 squarings' rounding
    assert _rel(out, out0) < tol and _rel(tan, tan0) < tol
    w = jax.tree_util.tree_map(lambda o: jax.random.normal(jax.random.key(3), o.shape), out0)
    scalar = lambda g: (
        lambda *z: sum(
            jnp.sum(jnp.real(o * c) / jnp.max(jnp.abs(c0)))
            for o, c, c0 in zip(
                jax.tree_util.tree_leaves(jax.vmap(g)(*z)),
                jax.tree_util.tree_leaves(w),
                jax.tree_util.tree_leaves(out0),
                strict=True,
            )
        )
    )
    if name in ("solve", "expm", "svd", "eig_distinct"):  # reverse mode: a few values
        grad = jax.grad(scalar(f), argnums=tuple(range(len(args))))(*args)
        grad0 = jax.grad(scalar(ref), argnums=tuple(range(len(args))))(*args)
        assert _rel(grad, grad0) < 1e-10
    jacfwd = jax.vmap(jax.jacfwd(f))
    assert max(_lapack_ranks(jacfwd, *args)) == 2
    assert max(_lapack_ranks(jax.grad(scalar(f)), *args)) == 2


def test_second_derivatives_go_through_the_rules():
    # A Hessian-vector product (forward over reverse) of solve and expm against JAX's.
    a, b, t = _SQ[0], _RHS[0], jax.random.normal(jax.random.key(5), (4, 4))
    for f, ref in ((_linalg.solve, jnp.linalg.solve), (_linalg.expm, jax.scipy.linalg.expm)):
        args = (a, b) if f is _linalg.solve else (0.7 * a,)

        def hvp(g, args=args):
            scalar = lambda x: jnp.sum(jnp.sin(g(x, *args[1:])))
            return jax.jvp(jax.grad(scalar), (args[0],), (t,))[1]

        np.testing.assert_allclose(hvp(f), hvp(ref), rtol=1e-10, atol=1e-12)
