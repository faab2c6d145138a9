"""Gauss-Newton fit of damped modes to a free response, Eqs. (46), (57)-(58), by variable
projection on optimistix."""

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from .. import _linalg
from .._checks import concrete
from .._solution import RESULTS, IdentificationError, error_if_failed, message
from ._basis import amplitudes, basis, project
from ._data import free_response
from ._solution import DampedModes, ModalFit
from .era import era
from .spectral import spectral_peaks

# Columns of the (column-normalised) modal basis whose QR pivot falls below this fraction
# of the largest are numerically dependent: two fitted modes have merged.
_BASIS_RCOND = 1e-11
# A mode is resolved when the standard errors of its alpha and omega are below this
# fraction of |lambda|, it is positively damped and shows at least half a cycle.
_RESOLVED_STD = 0.05
# ... and its part of the fitted signal is this many times the noise level for its unknowns.
_NOISE_MODE = 3.0


def _residual(y, args):
    tau, X, sw, scale, damped, xnorm = args
    alpha, omega = _unpack(y, scale, damped)
    Q, _, _, QtX, Xw = project(tau, X, sw, alpha, omega)
    return ((Xw - Q @ QtX) / xnorm).reshape(-1)


def _unpack(y, scale, damped):
    if damped:
        k = y.shape[0] // 2
        return y[:k] * scale, y[k:] * scale
    return jnp.zeros_like(y), y * scale


def _initial(record, initial, n_modes, damped, quantity):
    if initial is None or (isinstance(initial, str) and initial == "era"):
        sol = era(
            record, order=None if n_modes is None else 2 * n_modes, quantity=quantity, throw=False
        )
        return sol.value.alpha, sol.value.omega
    if isinstance(initial, str) and initial == "fft":
        modes = spectral_peaks(record, n_modes, quantity=quantity, throw=False).value
        return modes.alpha, modes.omega
    if isinstance(initial, str):
        raise ValueError(
            f"`initial` must be None, 'era', 'fft', DampedModes or (alpha, omega); got {initial!r}."
        )
    if isinstance(initial, ModalFit):
        initial = initial.value
    if isinstance(initial, DampedModes):
        return initial.alpha, initial.omega
    if isinstance(initial, tuple) and len(initial) == 2:
        alpha, omega = (jnp.asarray(v, dtype=jnp.float64) for v in initial)
        if alpha.shape != omega.shape or omega.ndim != 1:
            raise ValueError(
                "`initial=(alpha, omega)` needs two 1-D arrays of the same length (one per mode); "
                f"got shapes {alpha.shape} and {omega.shape}."
            )
        return alpha, omega
    raise TypeError(
        "`initial` must be None, 'era', 'fft', a DampedModes or a pair (alpha, omega), got "
        f"{type(initial).__name__}."
    )


def default_solver() -> optx.AbstractLeastSquaresSolver:
    """An optimistix alternative to the default iteration: Gauss-Newton with a QR linear solve (about 30x faster under vmap on CPU than the
    automatic choice). Built on demand: constructing optimistix solvers initialises the
    JAX backend, which must not happen at import (host device counts are set before)."""
    return optx.GaussNewton(rtol=1e-10, atol=1e-12, linear_solver=lx.QR())


def fit_damped_modes(
    record,
    initial=None,
    *,
    solver: optx.AbstractLeastSquaresSolver | None = None,
    max_steps: int = 100,
    damped: bool = True,
    n_modes: int | None = None,
    quantity: str | None = None,
    throw: bool = True,
) -> ModalFit:
    r"""Fit Eq. (58), $x(t) = 2\sum_i e^{-\alpha_i t}(C_i\cos\omega_i t - S_i\sin\omega_i t)$,
    to a multi-channel free response (Eq. 46, $\alpha_i = 0$, when `damped=False`).

    $\alpha_i$ and $\omega_i$ are shared by all channels; $C_i, S_i$ are per channel. The
    amplitudes enter linearly, so they are eliminated by a least-squares solve inside the
    residual (variable projection, Golub-Pereyra): the Gauss-Newton iteration (the paper's
    "differential correction") runs on the 2k nonlinear unknowns $(\alpha, \omega)$ only,
    through `optimistix.least_squares` with the solver passed in.

    **Arguments:**

    - `record`: a [`jaxvib.TimeRecord`][] of a free response; times are measured from its
      first sample. Row `weights` are honoured.
    - `initial`: the starting eigenvalues: `None` or `"era"` (the Eigensystem Realization
      Algorithm, [`jaxvib.era`][], which separates closely spaced modes), `"fft"` (peaks of
      the power spectral density, [`jaxvib.spectral_peaks`][]), a `DampedModes`, or a pair
      `(alpha, omega)`. Under `jit`/`vmap` give the arrays, or `n_modes` with `"era"`.
    - `solver`: `None` (default) for jaxvib's own variable-projection Gauss-Newton (below),
      or an optimistix least-squares solver, e.g. `optx.GaussNewton(rtol, atol,
      linear_solver=lx.QR())` (QR for the step is about 30x faster under `vmap` on CPU than
      the automatic choice) or `optx.LevenbergMarquardt(rtol, atol)`; their tolerances act
      on (alpha, omega) divided by the largest starting frequency.
    - `max_steps`: iteration budget.
    - `damped`: fit the damped model (default) or the undamped Eq. (46).
    - `n_modes`: number of modes for the automatic start (default: ERA's order choice).
    - `quantity`: `"x"` (default when measured), `"v"` or `"a"`; the model form is the same.
    - `throw`: raise when the fit does not converge; with `throw=False` the code is in
      `result` (use this under `jax.vmap`).

    **Default iteration.** Gauss-Newton on the 2k nonlinear unknowns with Kaufman's
    variable-projection Jacobian (assembled in closed form: each unknown moves two basis
    columns), unit-norm Jacobian columns, a truncated-SVD step (a mode carrying no signal,
    or a direction two merged modes leave undetermined, gets no step), and the step
    halved (up to 10 times) until the cost decreases. It stops at the noise floor: when the step's predicted cost decrease
    $\|J\delta\|^2$ is below a quarter of the residual variance $s^2 = \|r\|^2/\nu$, i.e.
    the step is under half a standard error (in the metric $J^TJ/s^2$) and further steps
    only move within the noise; on noise-free data, when the step is below 1e-10 of the
    unknowns. A step that cannot decrease the cost ends the iteration as not converged.
    So a converged fit may hold modes the data do not resolve (they wander within their
    large standard errors): read `stats["resolved"]`.

    **Returns:** a [`jaxvib.ModalFit`][]: `value` (a [`jaxvib.DampedModes`][], modes sorted by
    omega), `result` (`RESULTS.fit_not_converged` if the iteration did not converge, or two
    modes merged into a dependent basis), `stats` (`iterations`, `residual_norm`,
    `basis_pivot_ratio`, `alpha_std` and `omega_std`: first-order standard errors from the
    variable-projection Jacobian, `resolved`: per-mode quality flag, True when both
    standard errors are below 5 % of |lambda|, alpha > 0, at least half a cycle fits
    in the record, the mode is not spurious and its part of the fit is over 3 times what
    its unknowns would pick up from the residual's noise), `mode_contributions`, and with the
    automatic start `dropped`. `RESULTS.spurious_modes` when a returned mode carries less
    than 1e-6 of the signal or decays within one sample (a given start, or under jit).

    **Resolvable modes only.** With the automatic start (`initial` None or `"era"`, outside
    jit) the modes that do not resolve are dropped and the rest refitted (when the fit
    diverges, the highest starting mode goes first), so asking for more modes
    than heavily damped or noisy data hold returns the ones they do hold (`stats["dropped"]`
    counts the others); the result fails only when not one mode resolves.

    **Example:**

    ```python
    rec = jaxvib.simulate(jaxvib.systems.example2(), jaxvib.Impulse([0.0, 1.0]), ts)
    sol = jaxvib.fit_damped_modes(rec)
    sol.value.eigenvalues(), sol.value.damping_ratios(), sol.stats["iterations"]
    ```
    """
    if solver is not None and not isinstance(
        solver, optx.AbstractLeastSquaresSolver | optx.AbstractMinimiser
    ):
        raise TypeError(
            "`solver` must be an optimistix least-squares solver such as "
            f"optx.GaussNewton(rtol=1e-10, atol=1e-12, linear_solver=lx.QR()), got {type(solver).__name__}."
        )
    tau, X, w = free_response(record, quantity, "fit_damped_modes")
    alpha0, omega0 = _initial(record, initial, n_modes, damped, quantity)
    sol = _fit(tau, X, w, alpha0, omega0, solver, max_steps, damped)
    automatic = initial is None or (isinstance(initial, str) and initial == "era")
    if automatic and concrete(sol.result):
        sol = _keep_resolved(sol, tau, X, w, alpha0, omega0, solver, max_steps, damped)
    if throw:
        if concrete(sol.result):
            if sol.result != RESULTS.successful:
                raise optx_error(sol)
        else:
            sol = error_if_failed(sol, sol.result)
    return sol


def _keep_resolved(sol, tau, X, w, alpha0, omega0, solver, max_steps, damped):
    # The automatic (ERA) start may hold more modes than the data resolve (heavy damping,
    # noise, too large an order): refit on the resolved ones; when the fit diverged or
    # resolved none, drop the highest starting mode (where ERA puts its noise modes and
    # the most heavily damped ones lie). Each pass has fewer
    # modes, so this ends; it fails only when not even one mode resolves.
    n_start = int(omega0.shape[0])
    a0, w0 = np.asarray(alpha0), np.asarray(omega0)
    while True:
        flags = np.asarray(sol.stats["resolved"])
        # A fit that converged with some modes carrying no signal (spurious_modes) keeps
        # its resolved modes like a successful one.
        ok = bool((sol.result == RESULTS.successful) | (sol.result == RESULTS.spurious_modes))
        if ok and flags.all():
            break
        if ok and flags.any():
            a0 = np.asarray(sol.value.alpha)[flags]
            w0 = np.asarray(sol.value.omega)[flags]
        elif a0.shape[0] > 1:
            keep = np.arange(a0.shape[0]) != int(np.argmax(np.hypot(a0, w0)))
            a0, w0 = a0[keep], w0[keep]
        else:
            break
        sol = _fit(tau, X, w, jnp.asarray(a0), jnp.asarray(w0), solver, max_steps, damped)
    stats = dict(sol.stats)
    stats["dropped"] = jnp.asarray(n_start - int(sol.value.omega.shape[0]))
    return ModalFit(value=sol.value, result=sol.result, stats=stats)


def optx_error(sol):
    st = sol.stats
    return IdentificationError(
        f"fit_damped_modes: {message(sol.result)} "
        f"(after {int(st['iterations'])} iterations, relative residual "
        f"{float(st['residual_norm']):.3g}, basis pivot ratio "
        f"{float(st['basis_pivot_ratio']):.3g}; a ratio near 0 means two modes merged: "
        "fit fewer modes)."
    )


# A fitted mode whose part of the fitted signal is below this fraction of the data, or
# that decays by e within one sample interval, is not a mode of the signal.
_SPURIOUS_RTOL = 1e-6


def _contributions(tau, X, w, alpha, omega, C, S):
    """Norm of each mode's part of the fitted signal, relative to the data (weighted)."""
    Phi = basis(tau, alpha, omega)
    k = alpha.shape[0]
    sw = jnp.sqrt(w)[:, None, None]
    parts = Phi[:, :k, None] * C.T[None] + Phi[:, k:, None] * S.T[None]  # (m, k, p)
    norm = jnp.sqrt(jnp.sum((parts * sw) ** 2, axis=(0, 2)))
    xn = jnp.linalg.norm(X * sw[:, :, 0])
    return norm / jnp.where(xn > 0, xn, 1.0)


# The default iteration stops when the Gauss-Newton step's predicted decrease of the cost
# is below this fraction of the residual variance (the step is then this fraction of a
# squared standard error: further steps only move within the noise), or when the step is
# below _STEP_RTOL of the parameters (noise-free data, quadratic convergence).
_NOISE_TOL = 0.25
_STEP_RTOL = 1e-10
_MAX_HALVINGS = 10
_DEAD_COLUMN = 1e-7
_SVD_RCOND = 1e-10


def _vp(tau, X, sw, y, scale, damped, xnorm):
    alpha, omega = _unpack(y, scale, damped)
    Q, R, norms, QtX, Xw = project(tau, X, sw, alpha, omega)
    r = (Xw - Q @ QtX) / xnorm
    return jnp.sum(r**2), r, Q, R, norms, QtX


def _kaufman_jacobian(tau, sw, y, scale, damped, xnorm, r, Q, R, norms, QtX):
    """Kaufman's variable-projection Jacobian of the residual, -P_perp (dPhi/dy) coef: each
    parameter moves only its mode's two basis columns, so it is assembled in closed form."""
    alpha, omega = _unpack(y, scale, damped)
    k = omega.shape[0]
    Phi = basis(tau, alpha, omega) * sw[:, None]
    coef = _linalg.solve_upper(R, QtX) / norms[:, None]  # (2k, p)
    C, S = coef[:k][None], coef[k:][None]
    Pc, Ps = Phi[:, :k, None], Phi[:, k:, None]
    t = tau[:, None, None]
    D = t * (Ps * C - Pc * S)  # d/d omega, (m, k, p)
    if damped:
        D = jnp.concatenate([-t * (Pc * C + Ps * S), D], axis=1)  # d/d alpha first
    D = D - jnp.einsum("mi,inp->mnp", Q, jnp.einsum("mi,mnp->inp", Q, D))
    J = -D * (scale / xnorm)
    return J.transpose(0, 2, 1).reshape(-1, D.shape[1])


def _gauss_newton(tau, X, sw, y0, scale, damped, xnorm, max_steps):
    """Damped Gauss-Newton on the variable-projection residual: Kaufman Jacobian with
    unit-norm columns, truncated-SVD step, step halving until the cost decreases, and the
    noise-floor stopping rule above. Returns (y, steps, converged)."""
    m, p = X.shape
    npar = y0.shape[0]
    n_lin = 2 * npar * p // (2 if damped else 1)
    dof = jnp.maximum(m * p - npar - n_lin, 1)

    def cond(state):
        i, _, _, done, _ = state
        return (i < max_steps) & ~done

    def body(state):
        i, y, ev, _, _ = state
        cost, r = ev[0], ev[1]
        J = _kaufman_jacobian(tau, sw, y, scale, damped, xnorm, *ev[1:])
        # Unit columns; a column below _DEAD_COLUMN of the largest belongs to a mode that
        # carries no signal (its parameters are undetermined): it gets no step, and
        # neither do exactly dependent directions (two merged modes), by the
        # truncated-SVD solve.
        d = jnp.linalg.norm(J, axis=0)
        live = d > _DEAD_COLUMN * jnp.max(d)
        d = jnp.where(live, d, 1.0)
        U, sv, Vt = _linalg.svd(jnp.where(live[None, :], J / d[None, :], 0.0))
        g = U.T @ r.reshape(-1)
        keep = sv > _SVD_RCOND * sv[0]
        g = jnp.where(keep, g, 0.0)
        step = -(Vt.T @ (g / jnp.where(keep, sv, 1.0))) / d
        pred = jnp.sum(g**2)
        small = (pred <= _NOISE_TOL * cost / dof) | (
            jnp.max(jnp.abs(step)) <= _STEP_RTOL * jnp.max(jnp.abs(y))
        )

        def halve(ls):
            t, _ = ls
            t = t / 2
            return t, _vp(tau, X, sw, y + t * step, scale, damped, xnorm)

        def worse(ls):
            t, e = ls
            return (~jnp.isfinite(e[0]) | (e[0] > cost)) & (t > 2.0**-_MAX_HALVINGS)

        t, new = jax.lax.while_loop(
            worse, halve, (jnp.asarray(1.0), _vp(tau, X, sw, y + step, scale, damped, xnorm))
        )
        better = jnp.isfinite(new[0]) & (new[0] <= cost)
        y = jnp.where(better, y + t * step, y)
        ev = jax.tree.map(lambda a, b: jnp.where(better, a, b), new, ev)
        ok = jnp.isfinite(pred) & small
        return i + 1, y, ev, ok | ~better, ok

    ev0 = _vp(tau, X, sw, y0, scale, damped, xnorm)
    state = (jnp.asarray(0), y0, ev0, jnp.asarray(False), jnp.asarray(False))
    steps, y, _, _, converged = jax.lax.while_loop(cond, body, state)
    return y, steps, converged


@eqx.filter_jit
def _fit(tau, X, w, alpha0, omega0, solver, max_steps, damped):
    scale = jnp.max(jnp.abs(omega0))
    scale = jnp.where(scale > 0, scale, 1.0)
    y0 = jnp.concatenate([alpha0, omega0]) / scale if damped else omega0 / scale
    xnorm = jnp.linalg.norm(X * jnp.sqrt(w)[:, None])
    xnorm = jnp.where(xnorm > 0, xnorm, 1.0)
    args = (tau, X, jnp.sqrt(w), scale, damped, xnorm)
    if solver is None:
        y, steps, converged = _gauss_newton(
            tau, X, jnp.sqrt(w), y0, scale, damped, xnorm, max_steps
        )
    else:
        res = optx.least_squares(_residual, solver, y0, args, max_steps=max_steps, throw=False)
        y, steps = res.value, res.stats["num_steps"]
        converged = res.result == optx.RESULTS.successful
    alpha, omega = _unpack(y, scale, damped)
    # A negative fitted frequency is the same mode with S of opposite sign.
    omega = jnp.abs(omega)
    order = jnp.argsort(omega)
    alpha, omega = alpha[order], omega[order]
    C, S, pivot = amplitudes(tau, X, w, alpha, omega)
    resid = jnp.linalg.norm(_residual(y, args))
    ok = (
        converged
        & jnp.isfinite(resid)
        & jnp.all(jnp.isfinite(C))
        & jnp.all(jnp.isfinite(S))
        & (pivot > _BASIS_RCOND)
    )
    result = RESULTS.where(ok, RESULTS.successful, RESULTS.fit_not_converged)
    contrib = _contributions(tau, X, w, alpha, omega, C, S)
    dt = jnp.min(jnp.diff(tau)) if tau.shape[0] > 1 else jnp.asarray(jnp.inf)
    spurious = (contrib < _SPURIOUS_RTOL) | (alpha * dt > 1.0)
    result = RESULTS.where(
        (result == RESULTS.successful) & jnp.any(spurious), RESULTS.spurious_modes, result
    )
    # First-order standard errors of (alpha, omega) from the variable-projection Jacobian
    # (Kaufman's form of Golub-Pereyra's): cov = s^2 (J^T J)^-1, s^2 the residual variance.
    J = _kaufman_jacobian(
        tau, args[2], y, scale, damped, xnorm, *_vp(tau, X, args[2], y, scale, damped, xnorm)[1:]
    )
    nres, npar = J.shape
    dof = jnp.maximum(nres - npar - 2 * npar * X.shape[1] // (2 if damped else 1), 1)
    s2 = resid**2 / dof
    R = _linalg.qr_r(J)
    Rinv = _linalg.solve_upper(R, jnp.eye(npar))
    std_y = jnp.sqrt(s2 * jnp.sum(Rinv**2, axis=1)) * scale
    if damped:
        k = npar // 2
        a_std, w_std = std_y[:k][order], std_y[k:][order]
    else:
        a_std, w_std = jnp.zeros_like(omega), std_y[order]
    lam_abs = jnp.sqrt(alpha**2 + omega**2)
    T = tau[-1] - tau[0]
    k_modes = omega.shape[0]
    resolved = (
        jnp.isfinite(omega)
        & jnp.isfinite(w_std)
        & jnp.isfinite(a_std)
        & (omega > jnp.pi / T)  # at least half a cycle in the record
        & ((alpha > 0) | (not damped))
        & (w_std < _RESOLVED_STD * lam_abs)
        & (a_std < _RESOLVED_STD * lam_abs)
        # Above the noise: a mode's part of the fit exceeds _NOISE_MODE times what its
        # nonlinear and amplitude unknowns pick up from pure noise (~ sqrt(n s^2)).
        & (contrib > _NOISE_MODE * jnp.sqrt((npar // k_modes + 2 * X.shape[1]) * s2))
    )
    stats = {
        "iterations": steps,
        "residual_norm": resid,
        "basis_pivot_ratio": pivot,
        "mode_contributions": contrib,
        "alpha_std": a_std,
        "omega_std": w_std,
        "resolved": resolved & ok & ~spurious,
    }
    return ModalFit(value=DampedModes(alpha, omega, C, S), result=result, stats=stats)
