r"""Parameter covariance, standard errors and the Cramér-Rao bound of output-error problems.

For Gaussian output noise of standard deviation $\sigma_c$ on channel c, the Fisher
information of the parameters $p$ (model parameters and, where estimated, initial states)
is $F = \sum_{j,c} \sigma_c^{-2}\,\partial_p y_{jc}\,\partial_p y_{jc}^T$, with the output
sensitivities $\partial_p y$ from JAX (forward mode through the zero-order-hold
recursion). The covariance of any unbiased estimator is at least $F^{-1}$ (Cramér-Rao);
maximum likelihood attains it asymptotically. Derived quantities (matrix entries,
eigenvalues, modal frequencies and damping ratios) get first-order (delta-method) standard
errors $\sqrt{\mathrm{diag}(G F^{-1} G^T)}$ with $G$ their Jacobian from `jax.jacfwd`.
The least-squares identifiers' `Identification.uncertainty` uses the same first-order
propagation in closed form (`least_squares_fields`: eigenvalue derivatives from the
eigenvectors of the state matrix, no `jax.jacfwd` through the eigenvalue problem).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.stats as jss
import numpy as np
from jaxtyping import Array, Complex, Float

from . import _linalg
from ._checks import as_float, concrete
from ._excitation import AbstractExcitation
from ._identify._output_model import (
    Structure,
    is_parametrised,
    make_sensors,
    make_structure,
    modal_quantities,
    predict,
    predict_continuous,
)
from ._measure import GaussianNoise
from ._model import StructuralModel
from ._simulate import Diffrax, ZeroOrderHold


class Uncertainty(eqx.Module):
    r"""Covariance and standard errors of an output-error problem: the Cramér-Rao bound
    from [`jaxvib.cramer_rao`][], or the estimated covariance in
    `Identification.uncertainty` from [`jaxvib.OutputError`][].

    **Fields:**

    - `names`: one label per estimated parameter (model parameters, then the initial
      states `x0[i]`/`v0[i]` of each record where they are estimated).
    - `theta`: the parameter values (truth for a bound, the estimate for a fit).
    - `fisher`, `covariance`: the Fisher information and its inverse (all parameters).
    - `std`: standard deviations of the parameters, `sqrt(diag(covariance))`.
    - `matrices`, `matrix_std`: the estimated matrices (e.g. `MinvK`, `MinvC`, `D1` for the
      state-space structure; `C`, `K` for the structural one) and their standard errors.
    - `eigenvalues` (2n, sorted as `model.eigenvalues()`), `eigenvalue_std` (complex:
      std of the real part + 1j std of the imaginary part).
    - `frequencies`, `frequency_std`: modal frequencies |lambda| (rad/s) of the complex
      pairs (ascending), `damping_ratios`, `damping_std`: -Re(lambda)/|lambda|.
    - `noise_std`: per-channel noise standard deviation used (for the least-squares
      identifiers: the residual standard deviation of each output column of $ZP = U$).
    - `biased`: (boolean array) True when the estimator is biased under the data's noise:
      plain least squares with noisy regressors (errors in variables). Its covariance
      $\hat\sigma_c^2 (Z^T W Z)^{-1}$ then describes the spread only, not the error; the
      bias-compensated fit (`noise=`) is not flagged.

    The least-squares identifiers fill `fisher` with None (their covariance is the usual
    least-squares one, or the first-order sandwich of the compensated normal equations).
    """

    names: tuple[str, ...] = eqx.field(static=True)
    theta: Float[Array, " P"]
    fisher: Float[Array, "Q Q"]
    covariance: Float[Array, "Q Q"]
    std: Float[Array, " Q"]
    matrices: dict[str, Array]
    matrix_std: dict[str, Array]
    eigenvalues: Complex[Array, " 2n"]
    eigenvalue_std: Complex[Array, " 2n"]
    frequencies: Float[Array, " n"]
    frequency_std: Float[Array, " n"]
    damping_ratios: Float[Array, " n"]
    damping_std: Float[Array, " n"]
    noise_std: Float[Array, " p"]
    biased: Array = eqx.field(default=False, converter=jnp.asarray)

    def relative_std(self, name: str) -> jax.Array:
        """RMS relative standard error of a matrix: sqrt(sum std^2) / ||matrix||_F, the
        expected relative Frobenius error of an efficient estimator."""
        return jnp.sqrt(jnp.sum(self.matrix_std[name] ** 2)) / jnp.linalg.norm(self.matrices[name])

    def intervals(self, level: float = 0.95) -> dict[str, tuple[jax.Array, jax.Array]]:
        """Two-sided normal confidence intervals `(low, high)` at `level` for the
        frequencies, damping ratios and matrix entries."""
        z = jss.norm.ppf(0.5 + level / 2)
        out = {
            "frequencies": (
                self.frequencies - z * self.frequency_std,
                self.frequencies + z * self.frequency_std,
            ),
            "damping_ratios": (
                self.damping_ratios - z * self.damping_std,
                self.damping_ratios + z * self.damping_std,
            ),
        }
        for k, v in self.matrices.items():
            s = self.matrix_std[k]
            out[k] = (v - z * s, v + z * s)
        return out


def scaled_inverse(F):
    """Inverse of a symmetric positive (semi)definite matrix after diagonal scaling (the
    parameters' units differ by many orders), one LAPACK call per matrix under vmap."""
    d = jnp.sqrt(jnp.clip(jnp.diag(F), jnp.finfo(F.dtype).tiny))
    Fs = F / d[:, None] / d[None, :]
    inv = _linalg.solve(Fs, jnp.eye(F.shape[0], dtype=F.dtype))
    inv = (inv + inv.T) / 2
    return inv / d[:, None] / d[None, :], Fs


def build(structure: Structure, theta, fisher, names, noise_std) -> Uncertainty:
    """Covariance, standard errors and first-order propagation from a Fisher matrix whose
    leading `structure.size` rows/columns belong to `theta`."""
    cov, _ = scaled_inverse(fisher)
    P = structure.size
    cov_t = cov[:P, :P]

    def derived(th):
        lam, w, z = modal_quantities(structure, th)
        return structure.estimates(th), lam, w, z

    return Uncertainty(
        names=tuple(names),
        theta=theta,
        fisher=fisher,
        covariance=cov,
        std=jnp.sqrt(jnp.clip(jnp.diag(cov), 0.0)),
        **modal_fields(derived, theta, cov_t),
        noise_std=noise_std,
    )


def modal_fields(derived, theta, covariance) -> dict:
    r"""The derived fields of an `Uncertainty` (`matrices`,
    `eigenvalues`, `frequencies`, `damping_ratios` and their standard errors) by
    first-order propagation (`propagate`) of the covariance of `theta`;
    `derived(theta) -> (matrices, eigenvalues, frequencies, damping ratios)`, the
    eigenvalues complex (their real and imaginary parts are propagated separately)."""

    def real(th):
        mats, lam, w, z = derived(th)
        return mats, lam.real, lam.imag, w, z

    (mats, lr, li, w, z), (sm, slr, sli, sw, sz) = _propagate(real, theta, covariance)
    return dict(
        matrices=mats,
        matrix_std=sm,
        eigenvalues=lr + 1j * li,
        eigenvalue_std=slr + 1j * sli,
        frequencies=w,
        frequency_std=sw,
        damping_ratios=z,
        damping_std=sz,
    )


def least_squares_fields(matrices, state_matrix, theta, covariance) -> dict:
    r"""`modal_fields` of a least-squares estimate, in closed form (no `jax.jacfwd`).

    `matrices(theta) -> dict` must be linear in `theta` (the identified matrices, as
    `to_matrices` of the least-squares identifiers); `state_matrix(theta)` is the state
    matrix A of Eqs. (10)-(12) of the model at `theta`. The eigenvalue derivatives are the
    nondegenerate perturbation formula $d\lambda_k = w_k^H\,dA\,v_k$ ($w_k^H$ the rows of
    $V^{-1}$, so $w_k^H v_k = 1$): one pullback of A per real and imaginary part of each
    $w_k v_k^T$ (2 x 2n reverse passes through A, instead of one forward pass per
    parameter and the eigenvalue problem differentiated), then the frequencies
    $|\lambda|$ and damping ratios $-\mathrm{Re}\,\lambda/|\lambda|$ by the chain rule. The
    matrices' standard errors come from the diagonal of the covariance where each entry is
    one parameter times a constant (every least-squares identifier here), else from the
    full product. The values agree with `modal_fields` to rounding."""
    theta = jax.lax.stop_gradient(theta)
    covariance = jax.lax.stop_gradient(covariance)
    std = jnp.sqrt(jnp.clip(jnp.diag(covariance), 0.0))
    mats = matrices(theta)
    mat_std = _selection_std(matrices, theta, covariance, std)
    A, pullback = jax.vjp(state_matrix, theta)
    # (A may still depend on traced settings, e.g. a differentiated `known_mass`: the
    # eigenvectors get no derivative, which JAX's eig would decline.)
    lam, V = _linalg.eig(jax.lax.stop_gradient(A))
    # The order of `StructuralModel.eigenvalues()` (`_model._sort_eigenvalues`): ascending
    # |imag|, conjugates adjacent (negative imaginary part first), then by real part.
    order = jnp.lexsort((lam.real, lam.imag, jnp.round(jnp.abs(lam.imag), 10)))
    lam, V = lam[order], V[:, order]
    Wh = _linalg.solve(V, jnp.eye(V.shape[0], dtype=V.dtype))
    E = Wh[:, :, None] * V.T[:, None, :]  # E[k, i, j] = (w_k^H)_i (v_k)_j
    Jr = jax.vmap(pullback)(E.real.astype(A.dtype))[0]
    Ji = jax.vmap(pullback)(E.imag.astype(A.dtype))[0]
    up, Jr_up, Ji_up = lam[1::2], Jr[1::2], Ji[1::2]
    w = jnp.abs(up)
    z = -up.real / w
    Jw = (up.real[:, None] * Jr_up + up.imag[:, None] * Ji_up) / w[:, None]
    Jz = -Jr_up / w[:, None] + (up.real / w**2)[:, None] * Jw
    J = jnp.concatenate([Jr, Ji, Jw, Jz])
    var = jnp.sum((J @ covariance) * J, axis=1)
    s = jnp.sqrt(jnp.clip(var, 0.0))
    k, h = lam.shape[0], up.shape[0]
    return dict(
        matrices=mats,
        matrix_std=mat_std,
        eigenvalues=lam,
        eigenvalue_std=s[:k] + 1j * s[k : 2 * k],
        frequencies=w,
        frequency_std=s[2 * k : 2 * k + h],
        damping_ratios=z,
        damping_std=s[2 * k + h :],
    )


def _selection_std(matrices, theta, covariance, std):
    """Standard errors of the entries of the linear `matrices(theta)`: where every entry is
    one parameter times a constant (its Jacobian, concrete at trace time, has at most one
    nonzero per row) a gather of `std`, else the first-order product."""
    with jax.ensure_compile_time_eval():
        jac = jax.jacfwd(matrices)(jnp.zeros(theta.shape, theta.dtype))
    leaves, treedef = jax.tree_util.tree_flatten(jac)
    out = []
    for J in leaves:
        if isinstance(J, jax.core.Tracer):
            J2 = J.reshape(-1, theta.shape[0])
            var = jnp.einsum("ip,pq,iq->i", J2, covariance, J2)
            out.append(jnp.sqrt(jnp.clip(var, 0.0)).reshape(J.shape[:-1]))
            continue
        J2 = np.asarray(J).reshape(-1, theta.shape[0])
        nz = np.count_nonzero(J2, axis=1)
        if np.all(nz <= 1):
            idx = np.argmax(J2 != 0, axis=1)
            coef = np.abs(J2[np.arange(J2.shape[0]), idx])
            out.append((coef * std[idx]).reshape(J.shape[:-1]))
        else:
            var = jnp.einsum("ip,pq,iq->i", J2, covariance, J2)
            out.append(jnp.sqrt(jnp.clip(var, 0.0)).reshape(J.shape[:-1]))
    return jax.tree_util.tree_unflatten(treedef, out)


def state_names(n: int, records: int) -> tuple[str, ...]:
    out = []
    for k in range(records):
        tag = "" if records == 1 else f" (record {k + 1})"
        out += [f"x0[{i + 1}]{tag}" for i in range(n)] + [f"v0[{i + 1}]{tag}" for i in range(n)]
    return tuple(out)


def _held_force(excitation, ts, r: int):
    if isinstance(excitation, AbstractExcitation):
        if excitation.r != r:
            raise ValueError(
                f"`excitation` has {excitation.r} channels but the model has r = {r} force "
                "channels (columns of B)."
            )
        dt = ts[1] - ts[0]
        # As ZeroOrderHold: the value at each interval's midpoint is held over it.
        return excitation.sample(ts + dt / 2)
    u = as_float(excitation, "excitation")
    if u.ndim == 1:
        u = u[:, None]
    if u.shape != (ts.shape[0], r):
        raise ValueError(
            f"A sampled `excitation` must be (m, r) = ({ts.shape[0]}, {r}) held force values "
            f"(one row per sample time), got shape {u.shape}."
        )
    return u


def cramer_rao(
    model,
    excitation,
    ts,
    *,
    noise,
    quantities=("a",),
    dofs=None,
    structure: str = "state-space",
    initial_state: str = "estimate",
    x0=None,
    v0=None,
    simulator=None,
) -> Uncertainty:
    r"""Cramér-Rao lower bound of a planned experiment, before any data exist.

    $\mathrm{Cov}(\hat p) \succeq F^{-1}$, $F = \sum_{j,c}\sigma_c^{-2}\,\partial_p y_{jc}
    \partial_p y_{jc}^T$: the best covariance any unbiased estimator (in particular
    [`jaxvib.OutputError`][] with the same `structure`, sensors and `initial_state`) can
    reach from a record with Gaussian output noise, propagated to the matrix entries,
    eigenvalues, modal frequencies and damping ratios. The response is the exact
    zero-order-hold recursion (the force held at its value at each interval's midpoint,
    as `ZeroOrderHold()` simulates), so the bound is that of the sampled data; with
    `simulator=Diffrax()` the response to the continuous excitation itself (by diffrax, as
    `OutputError(excitation=..., simulator=Diffrax())` models it).

    Pure JAX: differentiable in the excitation's parameters (e.g.
    `jax.grad(lambda e: jnp.sum(cramer_rao(model, e, ts, noise=...).frequency_std))`, the
    objective of optimal input design) and vmap-able over designs (stack excitations with
    `eqx.filter_vmap`).

    **Arguments:**

    - `model`: the true [`jaxvib.StructuralModel`][], or a parametrised model (an object
      with `.model(theta) -> StructuralModel` and nominal `.theta`, e.g. from
      `jaxvib.systems`); then the bound is on its physical parameters and `structure` is
      ignored.
    - `excitation`: a jaxvib excitation (sampled at the midpoints of the intervals of `ts`)
      or an (m, r) array of the held force values.
    - `ts`: (m,) uniformly spaced sample times.
    - `noise`: a [`jaxvib.GaussianNoise`][] (`relative=` takes each channel's RMS over the
      noise-free record, `absolute=` the standard deviation; `on` is not consulted), or an
      array of per-channel standard deviations, shape (p,) in the channel order below.
    - `quantities`: the measured quantities, any of `"x"`, `"v"`, `"a"` (default
      accelerations only); channels are ordered x, v, a, each at every DOF in `dofs`.
    - `dofs`: the sensed model DOFs (0-based; default all).
    - `structure`: `"state-space"` (M^-1 K, M^-1 C, D1 all free: 2n^2 + nr parameters) or
      `"structural"` (symmetric C and K with M and B known: n(n+1) parameters).
    - `initial_state`: `"estimate"` (the initial x0, v0 are unknown nuisance parameters,
      as `OutputError` estimates them) or `"known"`.
    - `x0`, `v0`: the true initial state (default rest).
    - `simulator`: None or `ZeroOrderHold()` (default: the held midpoint values above), or
      `Diffrax(...)`: the response to the continuous `excitation` (a jaxvib excitation,
      not samples; `ts` need not be uniform) by `diffrax.diffeqsolve` with its settings,
      sensitivities by forward mode through the solve (`diffrax.ForwardMode`). Then the
      bound is differentiable in the excitation's parameters by forward mode
      (`jax.jacfwd`), not reverse mode.

    **Returns:** an [`jaxvib.Uncertainty`][] with `fisher`, `covariance`, `std`,
    `matrix_std`, `eigenvalue_std`, `frequency_std`, `damping_std` (the bound's standard
    deviations) beside the true values.

    **Example:**

    ```python
    chain = jaxvib.systems.spring_mass_chain(3, B=jnp.eye(3)[:, 2:])
    ts = jnp.arange(2000) * 0.5
    crb = jaxvib.cramer_rao(chain, force_samples, ts, noise=jaxvib.GaussianNoise(relative=0.01))
    crb.frequency_std / crb.frequencies      # best relative standard error per mode
    ```
    """
    if is_parametrised(model):
        true = model.model(jnp.asarray(model.theta, dtype=jnp.float64))
        S = make_structure(model, n=true.n, r=true.r)
    else:
        if not isinstance(model, StructuralModel):
            raise TypeError(
                "`model` must be a StructuralModel or a parametrised model (with `.model(theta)`"
                f" and `.theta`), got {type(model).__name__}."
            )
        true = model
        S = make_structure(structure, n=true.n, r=true.r, known_mass=true.M, B=true.B)
    if initial_state not in ("estimate", "known"):
        raise ValueError(f"`initial_state` must be 'estimate' or 'known', got {initial_state!r}.")
    n = S.n
    sensors = make_sensors(quantities, dofs, n)
    ts = as_float(ts, "ts", ndim=1)
    if ts.shape[0] < 2:
        raise ValueError("`ts` needs at least two sample times.")
    if simulator is not None and not isinstance(simulator, Diffrax | ZeroOrderHold):
        raise TypeError(
            "`simulator` must be None, jaxvib.ZeroOrderHold() or jaxvib.Diffrax(...), got "
            f"{type(simulator).__name__}."
        )
    if isinstance(simulator, Diffrax):
        if not isinstance(excitation, AbstractExcitation):
            raise TypeError(
                "`excitation` must be a jaxvib excitation (a function of time) with "
                f"simulator=Diffrax(), got {type(excitation).__name__}; sampled forces are "
                "held over each interval (the default simulator)."
            )
        if excitation.r != S.r:
            raise ValueError(
                f"`excitation` has {excitation.r} channels but the model has r = {S.r} force "
                "channels (columns of B)."
            )

        def outputs(th, g, fwd):
            return predict_continuous(S, sensors, th, g, excitation, ts, simulator, forward=fwd)
    else:
        if concrete(ts):
            d = np.diff(np.asarray(ts))
            if not np.allclose(d, d[0], rtol=1e-9, atol=0) or d[0] <= 0:
                raise ValueError("`ts` must be increasing and uniformly spaced (zero-order hold).")
        dt = ts[1] - ts[0]
        u = _held_force(excitation, ts, S.r)

        def outputs(th, g, fwd):
            return predict(S, sensors, th, g, u, dt)

    return _bound(S, sensors, model, true, noise, initial_state, x0, v0, n, outputs)


def _bound(S, sensors, model, true, noise, initial_state, x0, v0, n, response):
    """The bound from `response(theta, g0, forward) -> (m, p)` outputs."""
    g0 = jnp.concatenate(
        [
            jnp.zeros(n) if x0 is None else as_float(x0, "x0", ndim=1),
            jnp.zeros(n) if v0 is None else as_float(v0, "v0", ndim=1),
        ]
    )
    if g0.shape != (2 * n,):
        raise ValueError(f"`x0` and `v0` must have shape ({n},).")
    theta = S.pack(model if is_parametrised(model) else true)
    y = response(theta, g0, True)  # forward mode throughout (jax.jacfwd in the excitation)
    sigma = _noise_std(noise, y, sensors)
    estimate_g0 = initial_state == "estimate"
    params = jnp.concatenate([theta, g0]) if estimate_g0 else theta
    P = S.size

    def outputs(p):
        g = p[P:] if estimate_g0 else g0
        return response(p[:P], g, True) / sigma[None, :]

    J = jax.jacfwd(outputs)(params)  # (m, p, Q)
    fisher = jnp.einsum("mcq,mcs->qs", J, J)
    names = S.names + (state_names(n, 1) if estimate_g0 else ())
    return build(S, theta, fisher, names, sigma)


def _noise_std(noise, y, sensors):
    p = sensors.p
    if isinstance(noise, GaussianNoise):
        return noise.sigma(y)
    s = as_float(noise, "noise")
    s = jnp.broadcast_to(s, (p,)) if s.ndim == 0 else s
    if s.shape != (p,):
        raise ValueError(
            f"`noise` as an array must hold one standard deviation per channel ({p}: "
            f"{', '.join(sensors.labels())}), got shape {s.shape}."
        )
    return s


def propagate(fun, theta, covariance):
    r"""First-order standard errors of `fun(theta)` (a pytree of real arrays):
    $\sqrt{\mathrm{diag}(J \Sigma J^T)}$ with $J$ from `jax.jacfwd`."""
    return _propagate(fun, theta, covariance)[1]


def _propagate(fun, theta, covariance):
    """`(fun(theta), its first-order standard errors)`: the one implementation of the
    delta method that `propagate`, `modal_fields` (Cramér-Rao, output error, the
    least-squares identifiers) share."""
    out = fun(theta)
    jac = jax.jacfwd(fun)(theta)

    def one(o, J):
        J2 = J.reshape(-1, theta.shape[0])
        var = jnp.einsum("ip,pq,iq->i", J2, covariance, J2)
        return jnp.sqrt(jnp.clip(var, 0.0)).reshape(jnp.shape(o))

    return out, jax.tree_util.tree_map(one, out, jac)
