r"""Modal validation: MAC, MPC, mode complexity, real normal modes, paired comparison of
identified and model modes, and the prediction fit of an identified model on held-out data."""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .. import _linalg
from .._checks import as_float
from .._record import TimeRecord


def _as_shapes(phi, name):
    phi = jnp.asarray(phi)
    if phi.ndim == 1:
        phi = phi[:, None]
    if phi.ndim != 2:
        raise ValueError(
            f"`{name}` must be (p, k): one mode shape per column at p sensors, got shape "
            f"{phi.shape}."
        )
    return phi


@jax.jit
def _mac(phi1, phi2):
    cross = jnp.abs(jnp.conj(phi1).T @ phi2) ** 2
    n1 = jnp.sum(jnp.abs(phi1) ** 2, axis=0)
    n2 = jnp.sum(jnp.abs(phi2) ** 2, axis=0)
    den = n1[:, None] * n2[None, :]
    return cross / jnp.where(den > 0, den, 1.0)


def mac(phi1, phi2=None) -> Float[Array, "k1 k2"]:
    r"""Modal Assurance Criterion
    $\mathrm{MAC}_{ij} = |\phi_{1,i}^H \phi_{2,j}|^2 / (\|\phi_{1,i}\|^2 \|\phi_{2,j}\|^2)$.

    **Arguments:** `phi1` (p, k1) mode shapes, one per column (real or complex); `phi2`
    (p, k2), default `phi1` (the auto-MAC). 1-D arrays count as one mode.

    **Returns:** the (k1, k2) MAC matrix, entries in [0, 1] (1: the same shape up to a
    complex scale).

    **Example:** `jaxvib.mac(identified_shapes, model_shapes)`.
    """
    phi1 = _as_shapes(phi1, "phi1")
    phi2 = phi1 if phi2 is None else _as_shapes(phi2, "phi2")
    if phi1.shape[0] != phi2.shape[0]:
        raise ValueError(
            f"`phi1` and `phi2` must be given at the same sensors: {phi1.shape[0]} vs "
            f"{phi2.shape[0]} rows."
        )
    return _mac(phi1, phi2)


@jax.jit
def mpc(phi) -> Float[Array, " k"]:
    r"""Modal Phase Collinearity (Pappa et al. 1993) of each column of `phi` (p, k):
    1 for a mode whose components are all in phase or in antiphase (a real normal mode up
    to a complex scale), towards 0 for a strongly complex mode. From the real and imaginary
    parts $a, b$: $((S_{aa} - S_{bb})^2 + 4 S_{ab}^2) / (S_{aa} + S_{bb})^2$."""
    phi = _as_shapes(phi, "phi")
    a, b = phi.real, phi.imag
    saa, sbb, sab = jnp.sum(a * a, 0), jnp.sum(b * b, 0), jnp.sum(a * b, 0)
    den = (saa + sbb) ** 2
    return ((saa - sbb) ** 2 + 4 * sab**2) / jnp.where(den > 0, den, 1.0)


def mode_complexity(phi) -> Float[Array, " k"]:
    """1 - MPC: 0 for a real (normal) mode, up to 1 for a travelling-wave-like mode."""
    return 1.0 - mpc(phi)


@jax.jit
def real_modes(phi) -> Float[Array, "p k"]:
    r"""Real normal modes from complex ones: each column rotated by the phase that makes
    it as real as possible ($\theta = \tfrac12 \arg\sum_i \phi_i^2$, the principal axis of
    its components in the complex plane), then its real part, scaled to a unit largest
    entry. Exact for proportionally damped structures; an approximation otherwise (see
    `mode_complexity`)."""
    phi = _as_shapes(phi, "phi")
    theta = 0.5 * jnp.angle(jnp.sum(phi**2, axis=0))
    rot = (phi * jnp.exp(-1j * theta)[None, :]).real
    big = jnp.take_along_axis(rot, jnp.argmax(jnp.abs(rot), axis=0)[None, :], axis=0)[0]
    return rot / jnp.where(big != 0, big, 1.0)[None, :]


class ModePairing(eqx.Module):
    """Identified modes paired with reference (model) modes by `pair_modes`.

    **Fields:** `index` (k_ref,) the identified mode paired with each reference mode;
    `mac` (k_ref,) their MAC; `frequency_error` (k_ref,) relative natural-frequency errors;
    `damping_error` (k_ref,) absolute damping-ratio differences.
    """

    index: Int[Array, " k"]
    mac: Float[Array, " k"]
    frequency_error: Float[Array, " k"]
    damping_error: Float[Array, " k"]


@jax.jit
def _pair(lam_est, phi_est, lam_ref, phi_ref):
    w_est, w_ref = jnp.abs(lam_est), jnp.abs(lam_ref)
    M = _mac(phi_ref, phi_est)
    df = jnp.abs(w_ref[:, None] - w_est[None, :]) / w_ref[:, None]
    # The closest mode in frequency among those with a good MAC; MAC alone when none is.
    score = jnp.where(M > 0.5, df, 1e3 + (1 - M))
    idx = jnp.argmin(score, axis=1)
    z_est = -lam_est.real / w_est
    z_ref = -lam_ref.real / w_ref
    return ModePairing(
        index=idx,
        mac=M[jnp.arange(idx.shape[0]), idx],
        frequency_error=df[jnp.arange(idx.shape[0]), idx],
        damping_error=jnp.abs(z_est[idx] - z_ref),
    )


def pair_modes(lam_est, phi_est, lam_ref, phi_ref) -> ModePairing:
    r"""Pair identified modes with reference modes: each reference mode takes the
    identified mode nearest in natural frequency among those with MAC > 0.5 (the highest
    MAC when none reaches it).

    **Arguments:** `lam_est` (k,) identified eigenvalues (one per mode, e.g. the upper
    half-plane ones, rad/s) with shapes `phi_est` (p, k); `lam_ref` (k_ref,), `phi_ref`
    (p, k_ref) the model's, at the same sensors.

    **Returns:** a `ModePairing`.
    """
    phi_est, phi_ref = _as_shapes(phi_est, "phi_est"), _as_shapes(phi_ref, "phi_ref")
    lam_est, lam_ref = jnp.asarray(lam_est), jnp.asarray(lam_ref)
    if phi_est.shape[1] != lam_est.shape[0] or phi_ref.shape[1] != lam_ref.shape[0]:
        raise ValueError("Give one shape column per eigenvalue in `phi_est` and `phi_ref`.")
    if phi_est.shape[0] != phi_ref.shape[0]:
        raise ValueError("`phi_est` and `phi_ref` must be given at the same sensors.")
    return _pair(lam_est.astype(complex), phi_est, lam_ref.astype(complex), phi_ref)


@eqx.filter_jit
def _simulate_realisation(model, u):
    def step(g, uk):
        return model.A @ g + model.B @ uk, model.C @ g + model.D @ uk

    _, y0 = jax.lax.scan(step, jnp.zeros(model.A.shape[0]), u)

    # Free response rows C A^k, for the least-squares initial state.
    def free(G, _):
        return model.A @ G, model.C @ G

    _, O = jax.lax.scan(free, jnp.eye(model.A.shape[0]), None, length=u.shape[0])
    return y0, O


def predict(model, record: TimeRecord, *, initial_state: str = "estimate", outputs=None):
    r"""Simulate an identified `RealisationModel` from the measured inputs of `record`.

    **Arguments:** `model` a [`jaxvib.RealisationModel`][] (e.g.
    `RealisationModel.from_stats(solution.stats)` of `Subspace`); `record` with the same input channels
    in `f` and sampled at the model's `dt`; `initial_state`: `"estimate"` (least squares
    from the record, as a held-out comparison usually does) or `"zero"`; `outputs`: the
    measured quantities the model was identified with (default all of x, v, a present).

    **Returns:** `(y_predicted, y_measured)`, each (m, p).
    """
    if record.f is None:
        raise ValueError("`record` has no inputs `f`; predict needs the measured inputs.")
    if initial_state not in ("estimate", "zero"):
        raise ValueError(f"`initial_state` must be 'estimate' or 'zero', got {initial_state!r}.")
    qs = [q for q in ("x", "v", "a") if getattr(record, q) is not None]
    if outputs is not None:
        qs = [q for q in qs if q in outputs]
    y = jnp.concatenate([getattr(record, q) for q in qs], axis=1)
    if y.shape[1] != model.C.shape[0] or record.f.shape[1] != model.B.shape[1]:
        raise ValueError(
            f"The model has {model.C.shape[0]} outputs and {model.B.shape[1]} inputs; the "
            f"record has {y.shape[1]} and {record.f.shape[1]}."
        )
    y0, O = _simulate_realisation(model, record.f)
    if initial_state == "estimate":
        m, p = y.shape
        Ob = O.reshape(m * p, -1)
        U, s, Vt = _linalg.svd(Ob)
        keep = s > 1e-12 * s[0]
        g0 = Vt.T @ (
            jnp.where(keep, 1 / jnp.where(keep, s, 1.0), 0.0) * (U.T @ (y - y0).reshape(-1))
        )
        y0 = y0 + (Ob @ g0).reshape(m, p)
    return y0, y


def nrmse_fit(y_predicted, y_measured) -> Float[Array, " p"]:
    r"""Percent fit of each channel, $100\,(1 - \|y - \hat y\| / \|y - \bar y\|)$ (the
    normalised-root-mean-square measure of system-identification practice; 100 is
    perfect, 0 is no better than the mean, negative is worse)."""
    y_predicted = as_float(y_predicted, "y_predicted")
    y_measured = as_float(y_measured, "y_measured")
    if y_predicted.shape != y_measured.shape:
        raise ValueError(
            f"`y_predicted` {y_predicted.shape} and `y_measured` {y_measured.shape} differ."
        )
    num = jnp.linalg.norm(y_measured - y_predicted, axis=0)
    den = jnp.linalg.norm(y_measured - jnp.mean(y_measured, axis=0, keepdims=True), axis=0)
    return 100.0 * (1.0 - num / jnp.where(den > 0, den, 1.0))
