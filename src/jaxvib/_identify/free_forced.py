"""Identification from free plus forced response, Eqs. (39)-(61)."""

import warnings
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .. import _linalg
from .._checks import UNSET, as_float, renamed
from .._lstsq import finite
from .._modal.fit import fit_damped_modes
from .._modal.spectral import spectral_peaks
from .._model import StructuralModel
from .._record import TimeRecord
from .._solution import RESULTS, Identification, failure
from ._rows import as_rows
from .base import AbstractIdentifier

# Measured modal matrices with a larger condition number do not span the DOFs.
_MODES_MAX_CONDITION = 1e12


def _sandwich(E, D):
    # E^-T D E^-1 by two solves with E^T (no inverse): Y = E^-T D, then (E^-T Y^T)^T.
    Y = _linalg.solve(E.T, D)
    return _linalg.solve(E.T, Y.T).T


def _weighted_scalar_lstsq(q, h, w):
    # Per row i: the scalar s_i minimising sum_t w |s_i q_i(t) - h_i(t)|^2 (complex-safe).
    # A mode the force does not reach (h = 0) or that does not respond (q = 0) has no
    # scale: NaN, reported as rank deficiency with the mode named.
    num = jnp.sum(w[None, :] * jnp.conj(q) * h, axis=1)
    den = jnp.sum(w[None, :] * jnp.abs(q) ** 2, axis=1)
    hn = jnp.sum(w[None, :] * jnp.abs(h) ** 2, axis=1)
    s = jnp.where((den > 0) & (hn > 0), num / jnp.where(den > 0, den, 1.0), jnp.nan)
    r = s[:, None] * q - h
    rel = jnp.sqrt(jnp.sum(w[None, :] * jnp.abs(r) ** 2)) / jnp.sqrt(
        jnp.maximum(jnp.sum(w[None, :] * jnp.abs(h) ** 2), jnp.finfo(float).tiny)
    )
    return s, rel


class FreeForced(AbstractIdentifier):
    r"""M, C, K from a free response (the modes) plus a forced response (their scale),
    Eqs. (39)-(61).

    **Undamped** (`damped=False`, Eqs. 39-50): the free response is fitted by Eq. (46); each
    mode shape $e_i$ is the common direction of its cosine and sine amplitudes, normalised
    to the a priori mass when `known_mass` is given (Eq. 36). In modal coordinates
    $\eta = E^{-1}x$ (Eq. 48) the forced response obeys Eq. (47),
    $M_m(i)(\ddot\eta_i + \omega_i^2\eta_i) = (E^T f)_i$ with $K_m = [\omega^2]M_m$ (Eq. 44
    as corrected): n scalar linear least-squares problems for the n modal masses. Then
    $M = E^{-T}M_mE^{-1}$, $K = E^{-T}K_mE^{-1}$ (Eqs. 49-50), by solves.

    **Damped** (`damped=True`, Eqs. 51-61): the free response is fitted by Eq. (58); the
    state-space modes are $e_i = [a_i; \lambda_i a_i]$ (Eq. 56) with their conjugates. With
    $M^* = [[-K, 0], [0, M]]$, $K^* = [[0, K], [K, C]]$ and $K^*_m = -\Lambda M^*_m$, the
    modal equation (60), $M^*_m\dot\eta + K^*_m\eta = E^Tf^*$, gives for each mode
    $m_i(\dot\eta_i - \lambda_i\eta_i) = (\lambda_i a_i)^T f$ with $\eta = E^{-1}[x; \dot x]$:
    n complex scale factors, linear given the modes. Then
    $M^* = E^{-T}M^*_mE^{-1}$, $K^* = E^{-T}K^*_mE^{-1}$ hold M, C, K.

    Only n (complex) numbers come from the forced data, and they enter linearly, so exact
    data give M, C, K to the accuracy of the modal fit (Gauss-Newton converges
    quadratically to round-off: the paper's eight digits).

    **Scale:** by default the forced record fixes the modal masses. With `impulse=J` (the
    free response started at rest by the impulse J on the free record's force channels,
    e.g. `jaxvib.Impulse([0., 1.])`'s J) the free record alone fixes them: the amplitudes
    then equal $\eta_i(0) = 1$ in Eq. (59), so $m_i = \lambda_i a_i^T B J$
    (undamped: $M_m(i) = (e_i^TBJ)\,e_i^Te_i / (\omega_i e_i^T b_i)$, $b_i$ the sine
    amplitude); the forced record is then optional and only checked (`stats`).

    **Arguments:**

    - `damped`: fit Eq. (58) and identify C (default), or the undamped Eqs. (39)-(50).
    - `impulse`: the known impulse of the free response (see Scale), or None.
    - `known_mass`: a priori mass for normalising the measured modes (undamped), or None
      (`prior_mass=` is the deprecated spelling).
    - `estimate`: `"gauss_newton"` (default: the ERA start refined by Gauss-Newton) or
      `"fft"` (frequencies and shapes from the spectrum peaks only, as the paper's
      finite-Fourier-transform comparison in Example 1).
    - `solver`, `max_steps`: passed to [`jaxvib.fit_damped_modes`][].

    **Data:** `(free_record, forced_record)`; the free record alone when `impulse` is
    given. The forced record needs x and a (undamped) or x, v and a (damped), and `f`.

    **Example:**

    ```python
    sol = jaxvib.identify((free, forced), jaxvib.FreeForced())
    sol.model.M, sol.model.C, sol.model.K
    ```
    """

    damped: bool = eqx.field(static=True, default=True)
    impulse: jax.Array | None = None
    known_mass: jax.Array | None = None
    estimate: str = eqx.field(static=True, default="gauss_newton")
    solver: optx.AbstractLeastSquaresSolver | None = None
    max_steps: int = eqx.field(static=True, default=100)

    def __init__(
        self,
        damped: bool = True,
        impulse=None,
        known_mass=UNSET,
        estimate: str = "gauss_newton",
        solver=None,
        max_steps: int = 100,
        *,
        prior_mass=UNSET,
    ):
        self.damped = damped
        self.impulse = impulse
        self.known_mass = renamed(
            known_mass, prior_mass, new="known_mass", old="prior_mass", where="FreeForced"
        )
        self.estimate = estimate
        self.solver = solver
        self.max_steps = max_steps

    @property
    def prior_mass(self):
        """Deprecated spelling of `known_mass`."""
        warnings.warn(
            "FreeForced.prior_mass is deprecated; use .known_mass.",
            DeprecationWarning,
            stacklevel=2,
        )
        return self.known_mass

    cli_name: ClassVar[str] = "free-forced"
    cli_requires: ClassVar[tuple[str, ...]] = ("x",)
    gram_sufficient: ClassVar[bool] = False
    stats_keys: ClassVar[tuple[str, ...]] = (
        "residual_norm",
        "rank",
        "unknowns",
        "condition_number",
        "n_samples",
        "fit_iterations",
        "modal_masses",
        "eigenvalues",
        "modes_condition_number",
    )

    def truth(self, model):
        if not self.damped:  # the undamped method returns C = 0: nothing to compare
            return {"M": model.M, "K": model.K}
        return {"M": model.M, "C": model.C, "K": model.K}

    def estimates(self, solution):
        m = solution.model
        if not self.damped:
            return {"M": m.M, "K": m.K}
        return {"M": m.M, "C": m.C, "K": m.K}

    def min_samples(self, n: int, r: int) -> int:
        # The free-response fit has 2n decay rates and frequencies and 2n amplitudes per
        # channel: a necessary (not sufficient) count.
        return 4 * n

    def __check_init__(self):
        if self.estimate not in ("gauss_newton", "fft"):
            raise ValueError(f"`estimate` must be 'gauss_newton' or 'fft', got {self.estimate!r}.")

    def _split(self, data):
        if isinstance(data, TimeRecord):
            if self.impulse is None:
                raise ValueError(
                    "FreeForced needs (free_record, forced_record): the forced response fixes "
                    "the modal scale. Or give `impulse=` for a free response started by a "
                    "known impulse."
                )
            return data, None
        if not (isinstance(data, tuple | list) and len(data) == 2):
            raise TypeError("FreeForced data must be the pair (free_record, forced_record).")
        free, forced = data
        for name, rec in (("free_record", free), ("forced_record", forced)):
            if not isinstance(rec, TimeRecord):
                raise TypeError(f"`{name}` must be a TimeRecord, got {type(rec).__name__}.")
        if free.n != forced.n:
            raise ValueError(
                f"The free record has {free.n} channels and the forced record {forced.n}; "
                "both must be measured at the same DOFs."
            )
        need = ("x", "v", "a", "f") if self.damped else ("x", "a", "f")
        if self.impulse is None:
            forced.require(*need, who="FreeForced (forced record)")
        return free, forced

    def _modes(self, free):
        n = free.n
        free.require("x", who="FreeForced (free record)")
        if self.estimate == "fft":
            modes = spectral_peaks(free, n, throw=False).value
            if not self.damped:
                modes = eqx.tree_at(lambda m: m.alpha, modes, jnp.zeros(n))
            return modes, RESULTS.successful, {"fit_iterations": jnp.asarray(0)}
        sol = fit_damped_modes(
            free,
            "era",
            n_modes=n,
            damped=self.damped,
            solver=self.solver,
            max_steps=self.max_steps,
            throw=False,
        )
        st = {
            "fit_iterations": sol.stats["iterations"],
            "fit_residual": sol.stats["residual_norm"],
        }
        return sol.value, sol.result, st

    def fit(self, data) -> Identification:
        free, forced = self._split(data)
        n = free.n
        modes, fit_result, stats = self._modes(free)
        if self.damped:
            M, C, K, scale_stats, E = self._damped(modes, free, forced)
        else:
            M, C, K, scale_stats, E = self._undamped(modes, free, forced)
        stats.update(scale_stats)
        stats["eigenvalues"] = modes.eigenvalues()  # 2n, as models report them
        # The measured modal matrix E decides identifiability: its rank (singular values
        # above 1/_MODES_MAX_CONDITION of the largest) out of its columns.
        s = _linalg.svdvals(E)
        tiny = jnp.finfo(s.dtype).tiny
        E_cond = jnp.where(jnp.all(jnp.isfinite(s)), s[0] / jnp.maximum(s[-1], tiny), jnp.inf)
        stats["modes_condition_number"] = E_cond
        stats["condition_number"] = E_cond
        stats["rank"] = jnp.sum(s > s[0] / _MODES_MAX_CONDITION)
        stats["unknowns"] = jnp.asarray(E.shape[1])
        main = free if forced is None else forced
        stats["n_samples"] = jnp.sum(as_rows(main).w > 0)
        nan = jnp.asarray(jnp.nan)
        stats["residual_norm"] = stats.get("forced_residual", stats.get("fit_residual", nan))
        ok_scale = jnp.all(jnp.isfinite(stats["modal_masses"]))
        mats_ok = jnp.all(jnp.isfinite(M)) & jnp.all(jnp.isfinite(K)) & jnp.all(jnp.isfinite(C))
        ok_modes = E_cond < _MODES_MAX_CONDITION
        # Priority: the modes themselves, then their scale, then anything else non-finite.
        result = RESULTS.where(mats_ok, RESULTS.successful, RESULTS.modes_not_independent)
        result = RESULTS.where(ok_scale, result, RESULTS.mode_not_forced)
        result = RESULTS.where(ok_modes, result, RESULTS.modes_not_independent)
        result = RESULTS.where(fit_result == RESULTS.successful, result, fit_result)
        data_ok = finite(
            free.x, *(() if forced is None else (forced.x, forced.v, forced.a, forced.f))
        )
        result = RESULTS.where(data_ok, result, RESULTS.nonfinite_data)
        B = jnp.eye(n) if forced is None or forced.B is None else forced.B
        return Identification(
            model=StructuralModel(M=M, C=C, K=K, B=B, check=False), result=result, stats=stats
        )

    def _impulse_forces(self, free):
        J = as_float(self.impulse, "impulse", ndim=1)
        B = jnp.eye(free.n) if free.B is None else free.B
        if B.shape[1] != J.shape[0]:
            raise ValueError(
                f"`impulse` has {J.shape[0]} channels but the free record's B has "
                f"{B.shape[1]} columns; give one impulse per force channel."
            )
        return B @ J

    def _undamped(self, modes, free, forced):
        n = free.n
        # Eq. (46): both amplitude vectors of mode i are multiples of e_i; take their
        # common direction (leading left singular vector of [C_i, S_i]).
        CS = jnp.stack([modes.C.T, modes.S.T], axis=2)  # (k, p, 2)
        U, _, _ = jax.vmap(_linalg.svd)(CS)  # one mode at a time
        E = U[:, :, 0].T  # (p, k)
        if self.known_mass is not None:
            MA = as_float(self.known_mass, "known_mass")
            E = E / jnp.sqrt(jnp.einsum("ik,ij,jk->k", E, MA, E))[None, :]
        w2 = modes.omega**2
        if self.impulse is not None:
            BJ = self._impulse_forces(free)
            b = -2 * modes.S  # sine amplitudes of Eq. (46)
            Mm = (E.T @ BJ) * jnp.sum(E * E, axis=0) / (modes.omega * jnp.sum(E * b, axis=0))
            st = {"modal_masses": Mm}
        if forced is not None:
            rows = as_rows(forced)
            eta = _linalg.solve(E, rows.x.T)  # Eq. (48b)
            eta_dd = _linalg.solve(E, rows.a.T)  # Eq. (48a)
            h = E.T @ rows.forces().T
            q = eta_dd + w2[:, None] * eta
            Mm_f, rel = _weighted_scalar_lstsq(q, h, rows.w)
            if self.impulse is None:
                st = {"modal_masses": Mm_f}
            else:
                rel = jnp.sqrt(jnp.sum(rows.w[None, :] * (Mm[:, None] * q - h) ** 2)) / (
                    jnp.linalg.norm(h * jnp.sqrt(rows.w)[None, :])
                )
            st["forced_residual"] = rel
        Mm = st["modal_masses"]
        M = _sandwich(E, jnp.diag(Mm))
        K = _sandwich(E, jnp.diag(w2 * Mm))
        M, K = (M + M.T) / 2, (K + K.T) / 2
        return M, jnp.zeros((n, n)), K, st, E

    def _damped(self, modes, free, forced):
        n = free.n
        lam = -modes.alpha + 1j * modes.omega  # one per conjugate pair (Eq. 57)
        a = modes.mode_shapes()  # (p, k)
        # Eq. (56): e_i = [a_i; lambda_i a_i], the modes then their conjugates.
        top = jnp.concatenate([a, jnp.conj(a)], axis=1)
        Lam = jnp.concatenate([lam, jnp.conj(lam)])
        E = jnp.concatenate([top, top * Lam[None, :]], axis=0)
        if self.impulse is not None:
            BJ = self._impulse_forces(free).astype(a.dtype)
            # eta_i(0) = 1 for the fitted amplitudes: m_i = (lambda_i a_i)^T B J.
            m = lam * (a.T @ BJ)
            st = {"modal_masses": m}
        if forced is not None:
            rows = as_rows(forced)
            g = jnp.concatenate([rows.x, rows.v], axis=1).T.astype(E.dtype)
            gd = jnp.concatenate([rows.v, rows.a], axis=1).T.astype(E.dtype)
            eta = _linalg.solve(E, g)[:n]  # Eq. (59)
            eta_d = _linalg.solve(E, gd)[:n]
            h = (lam[:, None] * a.T) @ rows.forces().T.astype(a.dtype)  # (E^T f*)_i
            q = eta_d - lam[:, None] * eta  # Eq. (60) with K*_m = -Lambda M*_m
            m_f, rel = _weighted_scalar_lstsq(q, h, rows.w)
            if self.impulse is None:
                st = {"modal_masses": m_f}
            else:
                r = m[:, None] * q - h
                rel = jnp.sqrt(jnp.sum(rows.w[None, :] * jnp.abs(r) ** 2)) / jnp.sqrt(
                    jnp.sum(rows.w[None, :] * jnp.abs(h) ** 2)
                )
            st["forced_residual"] = rel
        m = st["modal_masses"]
        Mm = jnp.concatenate([m, jnp.conj(m)])
        Ms = _sandwich(E, jnp.diag(Mm))  # M* = [[-K, 0], [0, M]]
        Ks = _sandwich(E, jnp.diag(-Lam * Mm))  # K* = [[0, K], [K, C]]
        st["imaginary_residue"] = (jnp.linalg.norm(Ms.imag) + jnp.linalg.norm(Ks.imag)) / (
            jnp.linalg.norm(Ms.real) + jnp.linalg.norm(Ks.real)
        )
        M = Ms[n:, n:].real
        K = -Ms[:n, :n].real
        C = Ks[n:, n:].real
        sym = lambda X: (X + X.T) / 2
        return sym(M), sym(C), sym(K), st, E

    def explain(self, data, solution):
        code = failure(solution.result)
        st = {k: np.asarray(v) for k, v in solution.stats.items()}
        parts = [f"FreeForced: {RESULTS[code]}"]
        if code == RESULTS.fit_not_converged:
            parts.append(
                f"The free-response fit stopped after {int(st['fit_iterations'])} iterations "
                f"(relative residual {float(st.get('fit_residual', np.nan)):.3g})."
            )
        elif code == RESULTS.mode_not_forced:
            mm = st["modal_masses"]
            bad = [str(i + 1) for i in range(mm.shape[-1]) if not np.isfinite(mm[..., i]).all()]
            parts.append(
                f"Mode(s) {', '.join(bad)} (by ascending frequency) do not respond to the "
                "forced excitation."
            )
        elif code == RESULTS.modes_not_independent:
            parts.append(
                f"The measured modal matrix has rank {int(np.max(st['rank']))} of "
                f"{int(np.max(st['unknowns']))} (condition number "
                f"{float(np.max(st['modes_condition_number'])):.3g})."
            )
        return " ".join(parts)
