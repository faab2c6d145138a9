"""The LAPACK-backed linear algebra of the identifiers, batched one matrix at a time.

jaxlib 0.10's batched LAPACK kernels split a batch over XLA's intra-op thread pool
(`ParallelBatchMap`, when a batch holds more than ~2e5 elements of work) and block the
calling pool thread until the pieces are done; two such kernels running at once (two
independent `identify` calls in one `jax.vmap`, or programs on two host devices) can take
every thread of a small pool and deadlock (seen on 2 cores). Under `vmap` these wrappers
loop over the batch with `lax.map` instead, so each LAPACK call sees one matrix and runs on
its calling thread. Only on CPU: `lax.platform_dependent` picks the branch when the program
is lowered, so on a GPU (or any other backend) the batch goes to the backend's own batched
solver (cuSOLVER), as plain `jax.vmap` would.

Derivatives stay one matrix at a time too: each wrapper's `custom_jvp` rule computes its
primal outputs (and the factors the tangent needs, e.g. an inverse) with these wrappers,
and its tangent with matrix products and elementwise operations only. So `jvp`, `jacfwd`
and `grad` under `vmap` (OutputError's sensitivities, the Fisher information) never call a
batched LAPACK kernel, the tangent maps are transposable (reverse mode works), and higher
derivatives go through the same rules. The rules are the standard perturbation formulas
(those of `jax.lax.linalg`, checked against JAX's own derivatives in tests/test_linalg.py);
the tangents of solves use the explicit inverse of the (well-conditioned, identified)
matrix, which agrees with JAX's solve-based tangents to rounding. `expm` is a Pade-13
scaling-and-squaring whose one LAPACK step is `solve`, so it needs no rule of its own.
`eig` (eigenvector derivatives, which JAX declines without `enable_eigvec_derivs`) and
`qr_complete` (JAX differentiates only square complete QRs) keep JAX's own rules.
"""

import jax
import jax.numpy as jnp
import jax.scipy.linalg
from jax.custom_batching import custom_vmap


def _sequential(fn):
    """`fn`, looped over the batch with `lax.map` under `vmap` on CPU (no derivative rule)."""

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

    return seq


def _one_at_a_time(fn, tangent=None):
    """`fn` one matrix at a time under `vmap`; `tangent(primals, tangents)` returns
    `(outputs, output_tangents)` without batched LAPACK (None: JAX's rule for `fn`)."""
    seq = _sequential(fn)

    @jax.custom_jvp
    def wrapped(*args):
        return seq(*args)

    if tangent is None:

        @wrapped.defjvp
        def _jvp(primals, tangents):
            return jax.jvp(fn, primals, tangents)

    else:
        wrapped.defjvp(tangent)
    wrapped.__doc__ = fn.__doc__
    return wrapped


def _T(x):
    return jnp.swapaxes(x, -1, -2)


def _H(x):
    return jnp.conj(_T(x))


def _eye_like(a):
    return jnp.broadcast_to(jnp.eye(a.shape[-1], dtype=a.dtype), a.shape)


def _mul(A, x):
    """A @ x for a matrix or (as `jnp.linalg.solve` reads it) vector right-hand side x."""
    if x.ndim == A.ndim - 1:
        return (A @ x[..., None])[..., 0]
    return A @ x


def _inverse_of_differences(w):
    """F[i, j] = 1 / (w[j] - w[i]) off the diagonal, 0 on it."""
    eye = jnp.eye(w.shape[-1], dtype=w.dtype)
    return 1.0 / (eye + w[..., None, :] - w[..., :, None]) - eye


# --- solves -----------------------------------------------------------------------------


def _solve_jvp(primals, tangents):
    a, b = primals
    da, db = tangents
    x = solve(a, b)
    ainv = solve(a, _eye_like(a))
    return x, _mul(ainv, db - _mul(da, x))


solve = _one_at_a_time(jnp.linalg.solve, _solve_jvp)


def _triangular(lower, trans):
    def fn(a, b):
        return jax.scipy.linalg.solve_triangular(a, b, lower=lower, trans="T" if trans else 0)

    def rule(primals, tangents):
        a, b = primals
        da, db = tangents
        da = jnp.tril(da) if lower else jnp.triu(da)
        x = wrapped(a, b)
        inv = (solve_lower if lower else solve_upper)(a, _eye_like(a))
        if trans:  # a^T x = b
            return x, _mul(_T(inv), db - _mul(_T(da), x))
        return x, _mul(inv, db - _mul(da, x))

    wrapped = _one_at_a_time(fn, rule)
    return wrapped


solve_upper = _triangular(lower=False, trans=False)
solve_lower = _triangular(lower=True, trans=False)
solve_upper_t = _triangular(lower=True, trans=True)  # L^T x = b for lower-triangular L


def _cholesky_jvp(primals, tangents):
    (a,), (da,) = primals, tangents
    L = cholesky(a)
    Linv = solve_lower(L, _eye_like(L))
    X = Linv @ ((da + _H(da)) / 2) @ _H(Linv)
    phi = jnp.tril(X) - 0.5 * jnp.eye(X.shape[-1], dtype=X.dtype) * X
    return L, L @ phi


cholesky = _one_at_a_time(jnp.linalg.cholesky, _cholesky_jvp)


# --- symmetric and general eigenvalue problems ------------------------------------------


def _eigh_jvp(primals, tangents):
    (a,), (da,) = primals, tangents
    w, V = eigh(a)
    M = _H(V) @ ((da + _H(da)) / 2) @ V  # jnp.linalg.eigh symmetrises its input
    dw = jnp.real(jnp.diagonal(M, axis1=-2, axis2=-1))
    return (w, V), (dw, V @ (_inverse_of_differences(w).astype(M.dtype) * M))


eigh = _one_at_a_time(lambda a: tuple(jnp.linalg.eigh(a)), _eigh_jvp)
eig = _one_at_a_time(lambda a: tuple(jnp.linalg.eig(a)))


def _vinv_da_v(V, da):
    Vinv = solve(V, _eye_like(V))
    return Vinv @ da.astype(V.dtype) @ V


def _eigvals_jvp(primals, tangents):
    (a,), (da,) = primals, tangents
    w, V = eig_distinct(a)  # differentiable again: higher derivatives
    return w, jnp.diagonal(_vinv_da_v(V, da), axis1=-2, axis2=-1)


eigvals = _one_at_a_time(jnp.linalg.eigvals, _eigvals_jvp)


def _eig_distinct_jvp(primals, tangents):
    # Nondegenerate perturbation theory; LAPACK fixes each eigenvector's free complex
    # factor by a unit 2-norm and a real largest-magnitude component, and the tangent keeps
    # both: dv_j = u_j + c_j v_j with c_j = -Re(v_j* u_j) - i Im(u_kj) / v_kj.
    (a,), (da,) = primals, tangents
    w, V = eig_distinct(a)
    P = _vinv_da_v(V, da)
    dw = jnp.diagonal(P, axis1=-2, axis2=-1)
    U = V @ (_inverse_of_differences(w) * P)
    k = jnp.argmax(jnp.abs(V), axis=-2)
    mask = (jnp.arange(V.shape[-2])[:, None] == k[..., None, :]).astype(V.dtype)
    c = -jnp.real(jnp.sum(jnp.conj(V) * U, axis=-2)) - 1j * (
        jnp.imag(jnp.sum(mask * U, axis=-2)) / jnp.real(jnp.sum(mask * V, axis=-2))
    )
    return (w, V), (dw, U + V * c[..., None, :])


# Eigenvectors with derivatives (valid for distinct eigenvalues, as identified systems have
# generically): the subspace identifier's physical form differentiates through them.
eig_distinct = _one_at_a_time(
    lambda a: tuple(
        jax.lax.linalg.eig(a, compute_left_eigenvectors=False, enable_eigvec_derivs=True)
    ),
    _eig_distinct_jvp,
)


# --- singular values --------------------------------------------------------------------


def _svd_jvp(primals, tangents):
    (a,), (da,) = primals, tangents
    U, s, Vt = svd(a)
    V = _H(Vt)
    dS = _H(U) @ da @ V
    ds = jnp.real(jnp.diagonal(dS, axis1=-2, axis2=-1))
    sr = s[..., None, :].astype(a.dtype)  # s along columns
    k = s.shape[-1]
    eye = jnp.eye(k, dtype=s.dtype)
    diff = (s[..., None, :] + s[..., :, None]) * (s[..., None, :] - s[..., :, None])
    F = (1.0 / (diff + eye) - eye).astype(a.dtype)  # 1 / (s_j^2 - s_i^2) off the diagonal
    sinv = jnp.where(s == 0, 0.0, 1.0 / jnp.where(s == 0, 1.0, s))
    dSs, sdS = dS * sr, _T(sr) * dS
    dU = U @ (F * (dSs + _H(dSs)) + 0.5 * (dS - _H(dS)) * (eye * sinv[..., None, :]))
    dV = V @ (F * (sdS + _H(sdS)))
    m, n = a.shape[-2:]
    if m > n:
        daV = da @ V
        dU = dU + (daV - U @ (_H(U) @ daV)) / sr
    if n > m:
        daU = _H(da) @ U
        dV = dV + (daU - V @ (Vt @ daU)) / sr
    return (U, s, Vt), (dU, ds, _H(dV))


svd = _one_at_a_time(lambda a: tuple(jnp.linalg.svd(a, full_matrices=False)), _svd_jvp)


def _svdvals_jvp(primals, tangents):
    (a,), (da,) = primals, tangents
    U, s, Vt = svd(a)
    return s, jnp.real(jnp.diagonal(_H(U) @ da @ _H(Vt), axis1=-2, axis2=-1))


svdvals = _one_at_a_time(
    lambda a: jnp.linalg.svd(a, full_matrices=False, compute_uv=False), _svdvals_jvp
)


# --- QR ---------------------------------------------------------------------------------


def _qr_tangent(Q, R, da):
    # For m >= n (R square and invertible): dQ = Q (dO - X) + da R^-1, dR = (X - dO) R, with
    # X = Q^H da R^-1 and dO its strictly lower part minus that part's transpose.
    Rinv = solve_upper(R, _eye_like(R))
    daRinv = da @ Rinv
    X = _H(Q) @ daRinv
    low = jnp.tril(X, -1)
    dO = low - _H(low)
    if jnp.iscomplexobj(X):
        dO = dO + jnp.eye(X.shape[-1], dtype=X.dtype) * (X - jnp.real(X))
    return Q @ (dO - X) + daRinv, (X - dO) @ R


def _qr_jvp(primals, tangents):
    (a,), (da,) = primals, tangents
    Q, R = qr(a)
    dQ, dR = _qr_tangent(Q, R, da)
    return (Q, R), (dQ, dR)


def _qr_r_jvp(primals, tangents):
    (a,), (da,) = primals, tangents
    Q, R = qr(a)
    return R, _qr_tangent(Q, R, da)[1]


def _square_or_tall(rule, fn):
    """`rule` for m >= n (JAX differentiates no other reduced QR), JAX's rule otherwise."""

    def pick(primals, tangents):
        m, n = primals[0].shape[-2:]
        if m >= n:
            return rule(primals, tangents)
        return jax.jvp(fn, primals, tangents)

    return pick


_qr_fn = lambda a: tuple(jnp.linalg.qr(a, mode="reduced"))
_qr_r_fn = lambda a: jnp.linalg.qr(a, mode="r")
qr = _one_at_a_time(_qr_fn, _square_or_tall(_qr_jvp, _qr_fn))
qr_r = _one_at_a_time(_qr_r_fn, _square_or_tall(_qr_r_jvp, _qr_r_fn))
qr_complete = _one_at_a_time(lambda a: tuple(jnp.linalg.qr(a, mode="complete")))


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


# --- matrix exponential -----------------------------------------------------------------

# Pade-13 numerator/denominator coefficients and the largest 1-norm it serves unscaled in
# float64 (Higham 2005, "The scaling and squaring method for the matrix exponential
# revisited").
_PADE13 = (
    64764752532480000.0,
    32382376266240000.0,
    7771770303897600.0,
    1187353796428800.0,
    129060195264000.0,
    10559470521600.0,
    670442572800.0,
    33522128640.0,
    1323241920.0,
    40840800.0,
    960960.0,
    16380.0,
    182.0,
    1.0,
)
_THETA13 = 5.371920351148152


def _expm(a, max_squarings=16):
    """exp(a) by scaling, Pade-13 and squaring (NaN when it needs more than `max_squarings`
    squarings). Its one LAPACK step is `solve`, so it is one matrix at a time under `vmap`
    and differentiable (any order) through `solve`'s rule."""
    b = _PADE13
    norm = jnp.max(jnp.sum(jnp.abs(a), axis=-2), axis=-1)
    s = jax.lax.stop_gradient(jnp.maximum(0.0, jnp.ceil(jnp.log2(norm / _THETA13))))
    s = jnp.where(jnp.isfinite(s), s, 0.0)
    A = a * (2.0**-s)[..., None, None].astype(a.dtype)
    eye = _eye_like(A)
    A2 = A @ A
    A4 = A2 @ A2
    A6 = A4 @ A2
    U = A @ (
        A6 @ (b[13] * A6 + b[11] * A4 + b[9] * A2) + b[7] * A6 + b[5] * A4 + b[3] * A2 + b[1] * eye
    )
    V = A6 @ (b[12] * A6 + b[10] * A4 + b[8] * A2) + b[6] * A6 + b[4] * A4 + b[2] * A2 + b[0] * eye
    R = solve(V - U, V + U)

    def square(i, R):
        if R.ndim == 2:
            return jax.lax.cond(i < s, lambda R: R @ R, lambda R: R, R)
        return jnp.where((i < s)[..., None, None], R @ R, R)

    R = jax.lax.fori_loop(0, max_squarings, square, R)
    return jnp.where((s > max_squarings)[..., None, None], jnp.nan, R)


def expm(a):
    """Matrix exponential (up to 16 squarings: |a|_1 up to about 3.5e5)."""
    return _expm(a, 16)


def expm_wide(a):
    """Matrix exponential with up to 64 squarings (|a|_1 up to about 1e20)."""
    return _expm(a, 64)
