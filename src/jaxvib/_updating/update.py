"""Model updating from measured modes: Gauss-Newton in theta with exact modal sensitivities."""

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

from .. import _linalg
from .._checks import concrete
from .._model import StructuralModel
from .._parametrised._rank import NULL_SHARE, describe_null_space, null_share
from .._parametrised.base import AbstractParametrisedModel
from .._solution import RESULTS, IdentificationError, error_if_failed, message
from ._banded import BandedModes, bandwidth
from ._eigen import DenseModes, SubspaceModes, mac
from ._modes import MeasuredModes

_RCOND = 1e-8


class ModelUpdate(eqx.Module):
    """The result of [`jaxvib.update_model`][].

    **Fields:**

    - `theta`: all q parameters after updating (fixed ones at their nominal values).
    - `theta_std`: their standard errors from the modal data's (0 for fixed ones), by
      linearisation at the solution: cov = H^-1 J^T J H^-1 with J the whitened residual
      Jacobian and H = J^T J + regularisation (in the log coordinates, then mapped to theta).
    - `covariance`: (f, f) covariance of the free parameters (in theta).
    - `model`: the updated [`jaxvib.StructuralModel`][].
    - `result`: [`jaxvib.RESULTS`][]: `successful`, `fit_not_converged`, or
      `rank_deficient` (the modal data do not determine some free parameter; named by
      `explain_update`).
    - `stats`: `iterations`, `residual_norm` (whitened, sqrt of the sum of squares),
      `chi2_per_dof`, `pairs` (model mode index paired with each measured mode, by MAC at
      the nominal parameters), `mac` (MAC of each pair at the solution), `pairs_final`
      (pairing redone at the solution; differs from `pairs` if the pairing changed),
      `frequency_errors` (model minus measured, rad/s), `singular_values` and `determined`
      (per free parameter) of the column-scaled whitened Jacobian, `regularisation`.
    """

    theta: Float[Array, " q"]
    theta_std: Float[Array, " q"]
    covariance: Float[Array, "f f"]
    model: StructuralModel
    result: RESULTS
    stats: dict[str, Any]


# optimistix stops when both the step and the change of every residual are below
# atol + rtol |.|. At the rounding floor of a large FE model the whitened residuals still
# jitter: a 1000-DOF beam's omega_1 moves by ~4e-7 relative (4e-5 standard errors at 1 %)
# under a 1e-13 change of theta, because its assembled K (condition ~4e11) carries entry
# rounding that shifts the low eigenvalues by that much; the Gauss-Newton steps there are
# ~1e-7 in log theta. So the solver sees the residual in units of _F_SCALE standard errors
# (a Gauss-Newton step does not depend on that scale): the residual test means "changed by
# less than 1e-3 standard errors", and the step test is |dz| < 1e-6 (1 + |z|) in log theta.
# Gauss-Newton converges quadratically on exact data, so the last iterate is then ~1e-12
# from the solution on small models (or at the floor, ~1e-7, on the 1000-DOF beam).
_F_SCALE = 1e3


def _default_solver():
    # SVD (minimum-norm) steps, so a rank-deficient problem gives no NaN and the rank test
    # at the solution can name the undetermined parameters.
    return optx.GaussNewton(rtol=1e-6, atol=1e-6, linear_solver=lx.SVD())


def _solver_residual(z, args):
    return _residual(z, args) / _F_SCALE


def _model_modes(pm, theta, n_candidates, eigensolver):
    if isinstance(eigensolver, BandedModes) and hasattr(pm, "row"):
        # Blocks straight from the element entries: no dense matrix, no dense tangents.
        return eigensolver.modes_of(pm, theta, n_candidates)
    M, _, K = pm.matrices(theta)
    return eigensolver(K, M, n_candidates)


def default_eigensolver(n: int, pm=None):
    """Dense (all modes) up to 50 DOFs, shift-invert subspace iteration above: on
    block-tridiagonal matrices (`BandedModes`) when `pm` is an element assembly whose
    bandwidth is at most n / 8 (FE meshes numbered along their length), else dense.

    The dense path reduces to M^-1/2 K M^-1/2, whose low modes carry rounding of about
    eps lambda_max / lambda_j (1e-7 for a 100-DOF FE beam); shift-invert iteration resolves
    them to rounding (1e-12 measured on the same beam). Its default shift makes K + sM
    positive definite, so free-free models (rigid-body modes) need no argument."""
    if n <= 50:
        return DenseModes()
    if pm is not None and hasattr(pm, "row") and concrete(pm.row):
        w = bandwidth(pm)
        if w <= n // 8:
            return BandedModes(bandwidth=w)
    return SubspaceModes()


def _pair(pm, theta, modes: MeasuredModes, n_candidates, eigensolver, lam_phi=None):
    lam, Phi = _model_modes(pm, theta, n_candidates, eigensolver) if lam_phi is None else lam_phi
    sens = np.asarray(modes.sensors)
    macs = mac(modes.shapes, Phi[sens])
    # Rigid-body modes (zero frequency, up to the rounding of a large free-free model) are
    # never paired with a measured vibration mode.
    floor = jnp.maximum(1e-10 * jnp.max(jnp.abs(lam)), 1e-6 * jnp.min(modes.omega) ** 2)
    rigid = lam <= floor
    macs = jnp.where(rigid[None, :], -1.0, macs)
    return jnp.argmax(macs, axis=1)


def _residual(z, args):
    pm, modes, pairs, n_candidates, weight, eigensolver = args
    theta = pm.expand(pm.from_unconstrained(z))
    lam, Phi = _model_modes(pm, theta, n_candidates, eigensolver)
    lam, Phi = lam[pairs], Phi[np.asarray(modes.sensors)][:, pairs]
    omega = jnp.sqrt(jnp.clip(lam, 0.0))
    r_omega = (omega - modes.omega) / modes.omega_std
    # Mode-shape residual invariant to the model shape's scale and sign: the measured shape
    # minus its projection on the model shape.
    e = modes.shapes
    alpha = jnp.sum(e * Phi, axis=0) / jnp.sum(Phi * Phi, axis=0)
    r_shape = ((e - alpha[None, :] * Phi) / modes.shape_std).ravel()
    return jnp.concatenate([r_omega, r_shape, jnp.sqrt(weight) * z])


def update_model(
    parametrised: AbstractParametrisedModel,
    modes: MeasuredModes,
    *,
    regularisation: float | Array = 0.0,
    solver: optx.AbstractLeastSquaresSolver | None = None,
    max_steps: int = 100,
    n_candidates: int | None = None,
    eigensolver: DenseModes | SubspaceModes | None = None,
    throw: bool = True,
) -> ModelUpdate:
    r"""Update the free parameters of `parametrised` to match measured natural frequencies
    and mode shapes (sensitivity-based model updating).

    Each measured mode j is paired (by MAC, at the nominal parameters) with a model mode;
    the residual is

    $$r = \Big[\frac{\omega_j(\theta) - \tilde\omega_j}{\sigma_{\omega_j}},\;
    \frac{\tilde\phi_j - \alpha_j\phi_j(\theta)}{\sigma_{\phi_j}},\;
    \sqrt{\mu}\,z\Big],\quad \alpha_j = \frac{\tilde\phi_j^T\phi_j}{\phi_j^T\phi_j},$$

    with $\phi_j(\theta)$ the model shape at the sensors (so the scaling and sign of the
    measured shapes do not matter) and $z = \log(\theta/\theta_0)$ the free parameters in
    log coordinates (positivity; the Tikhonov term $\mu\|z\|^2$ penalises relative change
    from the nominal values). Minimised by Gauss-Newton on optimistix; the Jacobian is
    exact: JAX forward-mode through the assembly and the eigen-derivatives of
    `lowest_modes`. The undamped modes depend on M and K only, so damping parameters are
    never updated here (they are treated as fixed).

    **Arguments:**

    - `parametrised`: an [`jaxvib.AbstractParametrisedModel`][]; its `theta` is the prior
      (starting point and Tikhonov centre), its `free` mask the parameters to update.
      Frequencies and shapes fix only ratios of K to M: keep the masses (or one scale)
      fixed unless the data say more.
    - `modes`: [`jaxvib.MeasuredModes`][] (frequencies, shapes at sensor DOFs, standard
      errors).
    - `regularisation`: the Tikhonov weight mu (default 0: none). Choose it with
      [`jaxvib.l_curve`][] (misfit against parameter change over a grid of mu) or by the stated rule mu = 1 / prior_relative_std^2 (a Gaussian
      prior on log theta).
    - `solver`: an optimistix least-squares solver (default Gauss-Newton with SVD steps,
      rtol = atol = 1e-6). It sees the whitened residual divided by 1000, so its residual
      test (`atol`) is in thousands of standard errors: the default stops when no residual
      changes by more than 1e-3 standard errors and the step in log theta is below
      1e-6 (1 + |log theta / theta_0|), robust to the rounding floor of large FE models.
    - `n_candidates`: how many of the lowest model modes the pairing searches (default:
      all n up to 3 k + 6).
    - `eigensolver`: `DenseModes()` (all modes; default up to 50 DOFs) or
      `SubspaceModes(...)` (only the lowest, shift-invert subspace iteration; default
      above 50 DOFs; free-free models work with its default shift), both with exact
      eigenvalue and eigenvector derivatives. Rigid-body modes (eigenvalue ~0, or below
      1e-6 of the lowest measured omega^2) are never paired with a measured mode.
    - `throw`: raise (with an explanation naming the undetermined parameters) when the
      result is not successful; with `throw=False` the code is in `result`.

    **Returns:** a [`jaxvib.ModelUpdate`][].

    **Example:**

    ```python
    truss = jaxvib.parametrised_truss().with_free(["k1", "k2", "k3", "k4", "k5"])
    data = jaxvib.MeasuredModes.from_model(truss.scaled({"k3": 0.85}).model(), range(8), range(3, 8))
    jaxvib.update_model(truss, data).theta[:5]
    ```
    """
    if not isinstance(parametrised, AbstractParametrisedModel):
        raise TypeError(
            "`parametrised` must be a jaxvib parametrised model (e.g. jaxvib.fe_beam()), got "
            f"{type(parametrised).__name__}."
        )
    if not isinstance(modes, MeasuredModes):
        raise TypeError(
            "`modes` must be jaxvib.MeasuredModes (build it with MeasuredModes(...), "
            f".from_damped(...) or .from_model(...)), got {type(modes).__name__}."
        )
    pm = _without_damping(parametrised)
    n = pm.n
    if max(modes.sensors) >= n or min(modes.sensors) < 0:
        raise ValueError(
            f"`modes.sensors` must be DOFs 0..{n - 1} of the model, got {modes.sensors}."
        )
    k = modes.k
    nc = min(n, 3 * k + 6) if n_candidates is None else int(n_candidates)
    if not k <= nc <= n:
        raise ValueError(f"`n_candidates` must lie in [{k}, {n}], got {n_candidates}.")
    solver = _default_solver() if solver is None else solver
    eigensolver = default_eigensolver(n, pm) if eigensolver is None else eigensolver
    if isinstance(eigensolver, BandedModes) and hasattr(pm, "row") and concrete(pm.row):
        if bandwidth(pm) > eigensolver.b:
            raise ValueError(
                f"`eigensolver`: the model's bandwidth is {bandwidth(pm)}, more than the "
                f"BandedModes block size {eigensolver.b}; give bandwidth={bandwidth(pm)}."
            )
    sol = eqx.filter_jit(_update)(
        pm, modes, jnp.asarray(regularisation, float), solver, max_steps, nc, eigensolver
    )
    if throw:
        if concrete(sol.result):
            if sol.result != RESULTS.successful:
                raise IdentificationError(explain_update(parametrised, modes, sol))
        else:
            sol = error_if_failed(sol, sol.result)
    return sol


def _without_damping(pm):
    if not hasattr(pm, "acts_on"):
        return pm
    mk = pm.acts_on("M") | pm.acts_on("K")
    free = tuple(f and bool(a) for f, a in zip(pm.free, mk, strict=True))
    if not any(free):
        raise ValueError(
            "No free parameter of `parametrised` enters M or K: free some stiffness or "
            "mass parameters with with_free()."
        )
    return pm.with_free([nm for nm, f in zip(pm.names, free, strict=True) if f])


def _update(pm, modes, weight, solver, max_steps, nc, eigensolver):
    pairs = _pair(pm, pm.theta, modes, nc, eigensolver)
    args = (pm, modes, pairs, nc, weight, eigensolver)
    f = pm.free_index.size
    z0 = jnp.zeros(f)
    res = optx.least_squares(_solver_residual, solver, z0, args, max_steps=max_steps, throw=False)
    finite = jnp.all(jnp.isfinite(res.value))
    # A failed solve (non-finite) is analysed at the prior instead.
    z = jnp.where(finite, res.value, z0)
    theta = pm.expand(pm.from_unconstrained(z))
    # Whitened Jacobian of the data residuals at the solution (forward mode: f columns).
    J = jax.jacfwd(lambda zz: _residual(zz, args))(z)
    nd = modes.k * (1 + len(modes.sensors))
    Jd = J[:nd]
    H = Jd.T @ Jd + weight * jnp.eye(f)
    Hinv_JT = _linalg.solve(H, Jd.T)
    cov_z = Hinv_JT @ Hinv_JT.T
    dtheta = pm.from_unconstrained(z) * jnp.asarray(_positive(pm)) + (
        1.0 - jnp.asarray(_positive(pm))
    )
    cov = dtheta[:, None] * cov_z * dtheta[None, :]
    std = jnp.zeros(len(pm.names)).at[pm.free_index].set(jnp.sqrt(jnp.diagonal(cov)))
    norms = jnp.linalg.norm(Jd, axis=0)
    s, share, _, _ = null_share(Jd / jnp.where(norms > 0, norms, 1.0)[None, :], _RCOND)
    determined = (share <= NULL_SHARE) | (weight > 0)
    r = _residual(z, args)[:nd]
    ok = (res.result == optx.RESULTS.successful) & finite
    result = RESULTS.where(ok, RESULTS.successful, RESULTS.fit_not_converged)
    result = RESULTS.where(jnp.all(determined), result, RESULTS.rank_deficient)
    lam, Phi = _model_modes(pm, theta, nc, eigensolver)
    sens = np.asarray(modes.sensors)
    final_mac = mac(modes.shapes, Phi[sens][:, pairs])
    stats = {
        "iterations": res.stats["num_steps"],
        "residual_norm": jnp.linalg.norm(r),
        "chi2_per_dof": jnp.sum(r**2) / jnp.maximum(nd - modes.k - f, 1),
        "pairs": pairs,
        "pairs_final": _pair(pm, theta, modes, nc, eigensolver, (lam, Phi)),
        "mac": jnp.diagonal(final_mac),
        "frequency_errors": jnp.sqrt(jnp.clip(lam[pairs], 0.0)) - modes.omega,
        "singular_values": s,
        "determined": determined,
        "regularisation": weight,
    }
    M, C, K = pm.matrices(theta)
    model = StructuralModel(M=M, C=C, K=K, B=pm.B, check=False)
    return ModelUpdate(
        theta=theta, theta_std=std, covariance=cov, model=model, result=result, stats=stats
    )


def _positive(pm):
    return np.asarray(pm.positive, dtype=float)[pm.free_index]


def explain_update(parametrised, modes: MeasuredModes, solution: ModelUpdate) -> str:
    """Why an update failed, naming the parameters the modal data do not determine."""
    pm = _without_damping(parametrised)
    lines = [f"update_model: {message(solution.result)}"]
    st = solution.stats
    det = np.asarray(st["determined"])
    if not det.all():
        # Recompute the null space at the solution and name it.
        nc = min(pm.n, 3 * modes.k + 6)
        nc = max(nc, int(np.max(st["pairs"])) + 1)
        args = (pm, modes, st["pairs"], nc, jnp.asarray(0.0), default_eigensolver(pm.n, pm))
        z = pm.to_unconstrained(pm.restrict(solution.theta))
        J = jax.jacfwd(lambda zz: _residual(zz, args))(z)[: modes.k * (1 + len(modes.sensors))]
        norms = jnp.linalg.norm(J, axis=0)
        s, _, Vt, null = null_share(J / jnp.where(norms > 0, norms, 1.0)[None, :], _RCOND)
        lines += describe_null_space(pm.free_names, s, Vt, null)
        lines.append(
            f"{modes.k} modes at {len(modes.sensors)} sensors: measure more modes or sensors, "
            "fix those parameters (with_free), or regularise."
        )
    return " ".join(lines)


class LCurve(eqx.Module):
    """The result of [`jaxvib.l_curve`][]: for each Tikhonov `weight`, the whitened data
    `residual_norm` and the `solution_norm` ||z|| (z = log(theta / theta_0)), the `corner`
    index (largest curvature of the log-log curve) and its `weight_at_corner`, and the
    updates (a vmapped [`jaxvib.ModelUpdate`][])."""

    weights: Float[Array, " w"]
    residual_norm: Float[Array, " w"]
    solution_norm: Float[Array, " w"]
    corner: int
    weight_at_corner: float
    updates: ModelUpdate


def l_curve(parametrised, modes, weights, *, max_steps: int = 100, eigensolver=None) -> LCurve:
    r"""Choose the Tikhonov weight of [`jaxvib.update_model`][] by the L-curve.

    Runs the update for every weight (one `jax.vmap`), and returns the point of maximum
    curvature of $(\log\|r(\mu)\|, \log\|z(\mu)\|)$ (Hansen's corner), curvature from
    finite differences in $\log\mu$; weights whose update failed (see
    `updates.result`) are never chosen. `weights`: at least 3, ascending, positive (e.g.
    `jnp.logspace(-6, 2, 17)`).
    """
    w = np.asarray(weights, dtype=float)
    if w.ndim != 1 or w.size < 3 or np.any(w <= 0) or np.any(np.diff(w) <= 0):
        raise ValueError(
            "`weights` must be at least 3 positive, ascending Tikhonov weights, e.g. "
            f"jnp.logspace(-6, 2, 17); got {weights!r}."
        )
    pm = _without_damping(parametrised)

    def one(mu):
        return update_model(
            parametrised,
            modes,
            regularisation=mu,
            max_steps=max_steps,
            eigensolver=eigensolver,
            throw=False,
        )

    ups = jax.vmap(one)(jnp.asarray(w))
    z = jax.vmap(lambda th: pm.to_unconstrained(pm.restrict(th)))(ups.theta)
    eta = np.linalg.norm(np.asarray(z), axis=1)
    rho = np.asarray(ups.stats["residual_norm"])
    t = np.log(w)
    x, y = np.log(np.maximum(rho, 1e-300)), np.log(np.maximum(eta, 1e-300))
    dx, dy = np.gradient(x, t), np.gradient(y, t)
    ddx, ddy = np.gradient(dx, t), np.gradient(dy, t)
    kappa = (dx * ddy - dy * ddx) / np.maximum((dx**2 + dy**2) ** 1.5, 1e-300)
    kappa[[0, -1]] = -np.inf  # one-sided differences at the ends
    # Failed updates (and their neighbours, whose differences use them) cannot be corners.
    bad = ~np.isfinite(kappa) | (np.asarray(ups.result._value) != 0)
    kappa[bad | np.r_[bad[1:], False] | np.r_[False, bad[:-1]]] = -np.inf
    corner = int(np.argmax(kappa))
    return LCurve(
        weights=jnp.asarray(w),
        residual_norm=jnp.asarray(rho),
        solution_norm=jnp.asarray(eta),
        corner=corner,
        weight_at_corner=float(w[corner]),
        updates=ups,
    )
