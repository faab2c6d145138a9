r"""Chebyshev series on a record's time span (Eqs. 15-18): least-squares fit to samples with
an automatic degree, exact integration and differentiation by the recurrences.

The time map is $\tau = (2t - t_0 - t_1)/(t_1 - t_0) \in [-1, 1]$, so
$dt = (h/2)\,d\tau$ with $h = t_1 - t_0$. Series are coefficient arrays `(N, channels)`
of $T_0 .. T_{N-1}$; nothing is ever converted to monomials.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .. import _linalg

# Dropped terms are noise when their energy is within NOISE_Z standard deviations of
# white noise at the floor's level (a chi-square bound).
NOISE_Z = 3.0
# Round-off floor of a relative RMS residual in float64.
ROUNDOFF = 1e-14
# Relative precision of data stored in float32 (half its machine epsilon: the largest
# relative rounding error). Data whose every sample is a float32 number (a float32
# recorder, or a float32 file) have this quantisation floor instead of ROUNDOFF.
FLOAT32_ROUNDOFF = 2.0**-24
# A relative RMS residual within this factor of the precision floor counts as converged.
FLOOR_FACTOR = 4.0


def data_roundoff(y: Float[Array, "m c"]) -> Float[Array, " c"]:
    """The precision floor of each channel (relative RMS): `FLOAT32_ROUNDOFF` for a channel
    whose finite samples are all float32 numbers (quantised), else `ROUNDOFF`. Traceable."""
    fin = jnp.isfinite(y)
    y0 = jnp.where(fin, y, 0.0)
    is32 = jnp.all(y0.astype(jnp.float32).astype(y.dtype) == y0, axis=0)
    return jnp.where(is32, FLOAT32_ROUNDOFF, ROUNDOFF)
# The largest default number of terms is sqrt(MAX_TERMS_SQ_PER_SAMPLE * m): least squares
# on equispaced samples stays well conditioned (cond(basis) < ~15) while N^2 / m <~ 10.
MAX_TERMS_SQ_PER_SAMPLE = 9


def default_terms(m: int) -> int:
    """The default largest number of terms for m equispaced samples (static)."""
    return int(max(2, min(m - 2, np.floor(np.sqrt(MAX_TERMS_SQ_PER_SAMPLE * m)))))


def time_map(t: Float[Array, " m"]) -> tuple[Float[Array, " m"], Float[Array, ""]]:
    """`(tau, h)`: the samples mapped to [-1, 1] and the span h = t[-1] - t[0]."""
    h = t[-1] - t[0]
    tau = (2.0 * t - (t[0] + t[-1])) / h
    return jnp.clip(tau, -1.0, 1.0), h


def basis(tau: Float[Array, " m"], N: int) -> Float[Array, "m N"]:
    r"""The basis matrix $[T_0(\tau)\ \dots\ T_{N-1}(\tau)]$ by the three-term recurrence
    $T_{k+1} = 2\tau T_k - T_{k-1}$ (well conditioned on [-1, 1]: |T_k| <= 1)."""
    if N == 1:
        return jnp.ones_like(tau)[:, None]

    def step(carry, _):
        tkm1, tk = carry
        tkp1 = 2.0 * tau * tk - tkm1
        return (tk, tkp1), tkp1

    _, rest = jax.lax.scan(step, (jnp.ones_like(tau), tau), None, length=N - 2)
    cols = jnp.concatenate([jnp.ones_like(tau)[None], tau[None], rest], axis=0)
    return cols.T


def evaluate(coef: Float[Array, "N c"], tau: Float[Array, " m"]) -> Float[Array, "m c"]:
    """Values of the series `coef` at `tau`."""
    return basis(tau, coef.shape[0]) @ coef


def integration_matrix(N: int) -> np.ndarray:
    r"""(N+1, N) matrix taking the coefficients of f to those of $\int_{-1}^{\tau} f$.

    $\int T_0 = T_1$, $\int T_1 = T_2/4$, $\int T_k = T_{k+1}/(2(k+1)) - T_{k-1}/(2(k-1))$
    for k >= 2; the constant term makes the integral vanish at $\tau = -1$."""
    S = np.zeros((N + 1, N))
    for k in range(N):
        if k == 0:
            S[1, 0] += 1.0
        elif k == 1:
            S[2, 1] += 0.25
        else:
            S[k + 1, k] += 1.0 / (2 * (k + 1))
            S[k - 1, k] -= 1.0 / (2 * (k - 1))
    # T_j(-1) = (-1)^j: subtract the value at the left end.
    signs = (-1.0) ** np.arange(N + 1)
    S[0] -= signs @ S
    return S


def differentiation_matrix(N: int) -> np.ndarray:
    r"""(N, N) matrix taking the coefficients of f to those of $df/d\tau$:
    $f' = \sum_k d_k T_k$ with $d_k = (2/c_k)\sum_{j>k,\ j+k\ \mathrm{odd}} j\,a_j$,
    $c_0 = 2$, $c_k = 1$ otherwise (the inverse recurrence of the integral)."""
    D = np.zeros((N, N))
    for k in range(N):
        for j in range(k + 1, N, 2):
            D[k, j] = 2.0 * j
        if k == 0:
            D[k] /= 2.0
    return D


def integrate(coef: Float[Array, "N c"], h) -> Float[Array, "N+1 c"]:
    """Coefficients of the integral over physical time from the record start (vanishing
    at t0): the recurrence in tau times the chain-rule factor h/2."""
    S = jnp.asarray(integration_matrix(coef.shape[0]))
    return (0.5 * h) * (S @ coef)


def differentiate(coef: Float[Array, "N c"], h) -> Float[Array, "N c"]:
    """Coefficients of the derivative with respect to physical time (factor 2/h)."""
    D = jnp.asarray(differentiation_matrix(coef.shape[0]))
    return (2.0 / h) * (D @ coef)


class SeriesFit(eqx.Module):
    """A least-squares Chebyshev fit of sampled channels, with the residual at every number
    of terms up to `N_max`.

    **Fields:**

    - `coef`: (N_max, c) coefficients; those from index `terms` on are zero.
    - `terms`: the number of terms used (degree + 1), traced.
    - `residual`: (c,) relative RMS residual of each channel at `terms`.
    - `residual_by_terms`: (N_max,) the largest channel residual with 1..N_max terms.
    - `converged`: whether the residual reached the floor (noise or round-off) with a
      plateau of spare terms above `terms`.
    """

    coef: Float[Array, "N c"]
    terms: Int[Array, ""]
    residual: Float[Array, " c"]
    residual_by_terms: Float[Array, " N"]
    converged: jax.Array


def fit(
    tau: Float[Array, " m"],
    y: Float[Array, "m c"],
    w: Float[Array, " m"],
    N_max: int,
    terms: int | None = None,
    tol: float | None = None,
) -> SeriesFit:
    r"""Least-squares Chebyshev fit of every column of `y` (Eq. 15), through one QR of the
    weighted basis matrix, which gives the fit and its residual for every number of terms.

    The relative residual with N terms is
    $\rho_c(N) = \sqrt{\|r_c\|^2 / (m - N)} / \mathrm{rms}(y_c)$ (an estimate of the
    noise-to-signal ratio once the series has converged). With `terms=None` the number of
    terms is the smallest N at which, in every channel, the energy of the dropped terms
    N..N_max-1 is what white noise at the floor's level puts there (within `NOISE_Z`
    standard deviations of the chi-square count) or below round-off (`ROUNDOFF`). The
    fit is flagged not converged when that N leaves no plateau (fewer than
    max(4, N_max / 5) spare terms) and the residual is above `FLOOR_FACTOR` times the
    data's precision floor (`data_roundoff`: float64 round-off, or float32 quantisation
    for float32-valued channels): the residual was still falling at the largest degree,
    as for discontinuous signals; when a fixed `terms` leaves more than noise in the
    dropped terms; or when `tol` is given and some $\rho_c$ exceeds it.
    """
    sw = jnp.sqrt(w)
    Phi = basis(tau, N_max) * sw[:, None]
    yw = y * sw[:, None]
    Q, R = _linalg.qr(Phi)
    g = Q.T @ yw  # (N_max, c)
    # ||residual||^2 with N terms = floor + the energy of the dropped terms N..N_max-1:
    # tail sums of g^2, free of the cancellation in ||y||^2 - sum(g^2).
    floor2 = jnp.sum((yw - Q @ g) ** 2, axis=0)
    return _from_triangle(
        R, g, floor2, jnp.sum(yw**2, axis=0), jnp.sum(w > 0), terms, tol, data_roundoff(y)
    )


def fit_blocked(
    tau: Float[Array, " m"],
    y: Float[Array, "m c"],
    w: Float[Array, " m"],
    N_max: int,
    terms: int | None = None,
    tol: float | None = None,
    block: int = 4096,
) -> SeriesFit:
    r"""`fit` for records whose m x N_max basis is too large to hold: the triangle of the
    weighted $[\Phi\ y]$ is accumulated block by block (`lax.scan`, the QR of
    [triangle; block rows]), never holding more than `block` rows of the basis. Its
    leading N_max rows give R and $g = Q^T y$, the trailing c x c triangle the residual
    floor; the rest is `fit`'s. Memory O(block N_max + N_max^2)."""
    m, c = y.shape
    nb = -(-m // block)
    pad = nb * block - m

    def chunked(a):
        a = jnp.concatenate([a, jnp.zeros((pad,) + a.shape[1:], a.dtype)]) if pad else a
        return a.reshape((nb, block) + a.shape[1:])

    def step(T, x):
        tb, yb, wb = x
        sw = jnp.sqrt(wb)[:, None]
        A = jnp.concatenate([basis(tb, N_max) * sw, yb * sw], axis=1)
        return _linalg.qr_r(jnp.concatenate([T, A], axis=0)), None

    T, _ = jax.lax.scan(step, jnp.zeros((N_max + c, N_max + c)), (chunked(tau), chunked(y), chunked(w)))
    R, g, R22 = T[:N_max, :N_max], T[:N_max, N_max:], T[N_max:, N_max:]
    floor2 = jnp.sum(R22**2, axis=0)
    yy = jnp.sum(T[:, N_max:] ** 2, axis=0)  # the QR keeps column norms: ||y_c||^2
    return _from_triangle(R, g, floor2, yy, jnp.sum(w > 0), terms, tol, data_roundoff(y))


def _from_triangle(R, g, floor2, yy, m_eff, terms, tol, roundoff) -> SeriesFit:
    """The automatic degree, convergence and coefficients from the QR triangle R of the
    weighted basis, g = Q^T y, the residual floor ||y - Q g||^2 and ||y||^2 per channel,
    and the data's precision floor `roundoff` (relative RMS, per channel)."""
    N_max = R.shape[0]
    tail = jnp.cumsum((g**2)[::-1], axis=0)[::-1]  # tail[N] = sum_{k >= N} g_k^2
    dropped = jnp.concatenate([tail[1:], jnp.zeros((1, g.shape[1]))])  # with N = 1..N_max
    ms = yy / jnp.maximum(m_eff, 1)
    Ns = jnp.arange(1, N_max + 1)
    dof = jnp.maximum(m_eff - Ns, 1)
    scale = jnp.where(ms > 0, jnp.sqrt(ms), 1.0)
    rho = jnp.sqrt((floor2[None, :] + dropped) / dof[:, None]) / scale[None, :]  # (N, c)
    # Dropped terms count as noise when their energy is within NOISE_Z standard
    # deviations of what white noise of the floor's variance puts there, or at round-off.
    sigma2 = floor2 / jnp.maximum(m_eff - N_max, 1)
    k = (N_max - Ns).astype(g.dtype)[:, None]
    allowed = k * sigma2[None, :] * (1 + NOISE_Z * jnp.sqrt(2 / jnp.maximum(k, 1)))
    allowed = allowed + (roundoff[None, :] * scale[None, :]) ** 2 * m_eff
    ok = dropped <= allowed
    first = jnp.argmax(ok, axis=0) + 1  # per channel, 1-based number of terms
    auto = jnp.max(first)
    N = auto if terms is None else jnp.asarray(terms)
    plateau = max(4, N_max // 5)
    at = jnp.clip(N - 1, 0, N_max - 1)
    # Converged: a plateau of spare terms (the residual stopped falling), or a residual
    # at the data's own precision floor (then the series holds the data to their last
    # digit, whatever the spare terms: short or unevenly sampled records).
    at_floor = jnp.all(rho[at] <= FLOOR_FACTOR * roundoff)
    converged = ((auto <= N_max - plateau) | at_floor) & jnp.all(ok[at])
    if tol is not None:
        converged = converged & jnp.all(rho[at] <= tol)
    # Coefficients of the leading N terms: the triangular solve of the leading block,
    # written with masks so that N may be traced (a static shape, N_max).
    idx = jnp.arange(N_max)
    keep = idx < N
    Rm = jnp.where(keep[:, None] & keep[None, :], R, jnp.eye(N_max))
    gm = jnp.where(keep[:, None], g, 0.0)
    coef = _linalg.solve_upper(Rm, gm)
    return SeriesFit(
        coef=coef,
        terms=N,
        residual=rho[at],
        residual_by_terms=jnp.max(rho, axis=1),
        converged=converged,
    )
