r"""Nonresonant harmonic testing, Eqs. (22)-(23): force designs with independent amplitude
vectors, settling times, and steady-state amplitudes extracted from sampled time histories."""

import warnings
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _lstsq
from ._checks import UNSET, as_float, concrete, quantity_arg
from ._lstsq import finite
from ._model import AbstractModel
from ._record import SteadyStateRecord, TimeRecord
from ._solution import RESULTS, IdentificationError, error_if_failed, message

# The golden ratio's fractional part: its multiples are as evenly spread mod 1 as any
# sequence can be (three-distance theorem), which keeps the phase design well conditioned.
_GOLDEN = 0.6180339887498949

# Default transient tolerance of the settling time: the slowest transient has fallen to
# 1e-10 of its initial size, so the amplitudes are good to about ten digits.
DEFAULT_SETTLE_TOL = 1e-10


def harmonic_forces(
    K: int, r: int, *, amplitudes=1.0, phases=None
) -> tuple[Float[Array, "K r"], Float[Array, "K r"]]:
    r"""Force amplitude sets of Eq. (22) that stay independent across frequencies.

    Channel i at frequency $\omega_k$ applies $a_{ik}\sin(\omega_k t + \phi_{ik}) =
    S_{ik}\sin\omega_k t + C_{ik}\cos\omega_k t$ with $S_{ik} = a_{ik}\cos\phi_{ik}$,
    $C_{ik} = a_{ik}\sin\phi_{ik}$. The amplitudes enter the least-squares matrix directly
    (Eqs. 25-28, 32), so the K vectors must be independent: equal phases at every frequency,
    or phases that change with frequency by the same amount on every channel, make every
    $F_k = C_k - jS_k$ a multiple of one vector and the regression singular. The paper's
    remedy is to vary $\phi_{ik}$ *nonlinearly* with k; the default here is the quadratic
    rule $\phi_{ik} = 2\pi\,\mathrm{frac}(g\,(i+1)(k+1)^2)$, g the golden ratio's fraction:
    channels never share a phase ramp, and the phases are spread evenly over the circle.

    **Arguments:**

    - `K`: number of excitation frequencies (rows of the design).
    - `r`: number of force channels.
    - `amplitudes`: $a_{ik}$ (N): a scalar, (r,) per channel, or (K, r).
    - `phases`: optional (K, r) phases $\phi_{ik}$ (rad) to use instead of the default rule.

    **Returns:** `(force_sin, force_cos)`, each (K, r): the $S_k$ and $C_k$ of Eq. (22).
    The k-th test is `Harmonic(hypot(S[k], C[k]), omega[k], arctan2(C[k], S[k]))`.

    **Example:**

    ```python
    omega = jnp.arange(30) * 0.01 + 0.6
    S, C = jaxvib.harmonic_forces(30, 8)
    record = jaxvib.steady_state(jaxvib.systems.plane_truss(), omega, S, C)
    ```
    """
    for name, val in (("K", K), ("r", r)):
        if not isinstance(val, int | np.integer) or val < 1:
            raise ValueError(f"`{name}` must be a positive integer, got {val!r}.")
    if phases is None:
        k = np.arange(1, K + 1, dtype=np.float64)[:, None] ** 2
        i = np.arange(1, r + 1, dtype=np.float64)[None, :]
        # Exact integer products before the fractional part, so large K keep full accuracy.
        phi = jnp.asarray(2 * np.pi * np.mod(_GOLDEN * (k * i), 1.0))
    else:
        phi = as_float(phases, "phases", ndim=2)
        if phi.shape != (K, r):
            raise ValueError(f"`phases` must be (K, r) = ({K}, {r}), got {phi.shape}.")
    a = as_float(amplitudes, "amplitudes")
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim > 2 or (a.ndim == 2 and a.shape not in ((1, r), (K, r))):
        raise ValueError(
            f"`amplitudes` must be a scalar, (r,) = ({r},) or (K, r) = ({K}, {r}); got "
            f"shape {a.shape}."
        )
    a = jnp.broadcast_to(a, (K, r))
    return a * jnp.cos(phi), a * jnp.sin(phi)


def settling_time(model: AbstractModel, tol: float = DEFAULT_SETTLE_TOL) -> Float[Array, ""]:
    r"""Time for the slowest transient of `model` to decay to `tol` of its initial size:
    $t_s = \ln(1/\mathrm{tol}) / \alpha_{\min}$, $\alpha_{\min}$ the smallest decay rate
    $-\mathrm{Re}\,\lambda$ over the damped (non-rigid) eigenvalues.

    Rigid-body eigenvalues ($|\lambda| \le 10^{-5}\max|\lambda|$) are left out: their
    transient is a constant offset plus a linear drift, which `harmonic_amplitudes` fits
    (`detrend=1`) instead of waiting for. An undamped flexible mode gives `inf`: such a
    structure never settles (the method needs damping, as the paper says).

    **Arguments:** `model`: any jaxvib model; `tol`: the transient tolerance.

    **Returns:** the settling time in seconds (a scalar array).
    """
    if not isinstance(model, AbstractModel):
        raise TypeError(f"`model` must be a jaxvib model, got {type(model).__name__}.")
    lam = model.eigenvalues()
    mag = jnp.abs(lam)
    flexible = mag > 1e-5 * jnp.max(mag)
    alpha = jnp.min(jnp.where(flexible, -lam.real, jnp.inf))
    return jnp.where(alpha > 0, jnp.log(1.0 / tol) / jnp.where(alpha > 0, alpha, 1.0), jnp.inf)


class HarmonicAmplitudes(eqx.Module):
    r"""Steady-state amplitudes of Eq. (23) fitted to a time history (one or K tests).

    **Fields:**

    - `omega`: the excitation frequency (rad/s); shape (K,) for K tests.
    - `force_sin`, `force_cos`: $S_k$, $C_k$, shape (r,) or (K, r).
    - `response_sin`, `response_cos`: $A_k$, $B_k$ of the measured `quantity`, (n,) or (K, n).
    - `quantity`: `"x"` (displacement) or `"a"` (acceleration).
    - `B`: the force distribution of the record(s).
    - `result`: a [`jaxvib.RESULTS`][] code: `not_enough_samples` when the settling interval
      leaves fewer samples than fitted functions, `rank_deficient` when the basis is
      degenerate (record much shorter than a period), `nonfinite_data`.
    - `stats`: `residual` (RMS of what the fit leaves in the response, relative to the RMS
      of its harmonic part: near round-off for a record in steady state, larger when a
      transient remains or noise is present), `force_residual` (the same for the force),
      `settle` (the discarded interval, s), `n_samples` (samples used), `condition_number`
      of the basis.

    `record` gives the [`jaxvib.SteadyStateRecord`][] for identification. It does not
    check `result`: [`jaxvib.harmonic_amplitudes`][] raises on a failed fit by default
    (`throw=True`); with `throw=False` check `result` before identifying.
    """

    omega: Float[Array, "*K"]
    force_sin: Float[Array, "*K r"]
    force_cos: Float[Array, "*K r"]
    response_sin: Float[Array, "*K n"]
    response_cos: Float[Array, "*K n"]
    quantity: str = eqx.field(static=True)
    B: Float[Array, "*K n r"]
    result: RESULTS
    stats: dict

    @property
    def kind(self) -> str:
        """Deprecated: `"displacement"` or `"acceleration"`; use `quantity`."""
        warnings.warn(
            "HarmonicAmplitudes.kind is deprecated; use .quantity ('x' or 'a').",
            DeprecationWarning,
            stacklevel=2,
        )
        return {"x": "displacement", "a": "acceleration"}[self.quantity]

    @property
    def record(self) -> SteadyStateRecord:
        """The amplitudes as a SteadyStateRecord (Eqs. 22-23) with K = 1 or K rows.

        Never raises on a failed fit: the amplitudes go in as they are (non-finite ones
        make `identify` report `RESULTS.nonfinite_data`), and the fit's own code stays in
        `result`."""
        lead = lambda x, d: x[None] if x.ndim == d else x
        B = self.B if self.B.ndim == 2 else self.B[0]
        # A failed fit (inconsistent: wrong frequency, not steady) must not reach an
        # identification as numbers: its amplitudes go in as NaN.
        failed = jnp.atleast_1d(self.result != RESULTS.successful)[:, None]
        amps = tuple(
            jnp.where(failed, jnp.nan, lead(a, 1))
            for a in (self.force_sin, self.force_cos, self.response_sin, self.response_cos)
        )
        # Built on finite placeholders of the same shapes, then filled: the record's value
        # checks (meant for user input) would otherwise raise on a failed fit's NaNs.
        rec = SteadyStateRecord(
            lead(self.omega, 0), *(jnp.zeros_like(a) for a in amps), self.quantity, B
        )
        return eqx.tree_at(
            lambda r: (r.force_sin, r.force_cos, r.response_sin, r.response_cos), rec, amps
        )


def _one(record: TimeRecord, omega, quantity, settle, detrend, max_residual) -> HarmonicAmplitudes:
    Y = getattr(record, quantity)
    t = record.t
    start = t[0] + settle
    keep = (t >= start).astype(t.dtype)
    w = keep if record.weights is None else keep * record.weights
    n = Y.shape[1]
    # Centred and scaled time for the drift terms: keeps the basis well conditioned even
    # when the kept window sits thousands of seconds into the record.
    t0 = jnp.minimum(start, t[-1])
    tau = (2 * t - (t0 + t[-1])) / jnp.maximum(t[-1] - t0, jnp.finfo(t.dtype).tiny)
    cols = [jnp.sin(omega * t), jnp.cos(omega * t)]
    if detrend is not None:
        cols += [tau**d for d in range(detrend + 1)]
    Phi = jnp.stack(cols, axis=1)
    data = jnp.concatenate([Y, record.f], axis=1)
    sol = _lstsq.solve(Phi, data, w)
    theta = sol.P
    fit = Phi @ theta
    harm = Phi[:, :2] @ theta[:2]
    sw = jnp.sqrt(w)[:, None]

    def rel(a, b):
        nb = jnp.linalg.norm(b * sw)
        return jnp.linalg.norm(a * sw) / jnp.where(nb > 0, nb, 1.0)

    err = data - fit
    n_samples = jnp.sum(w > 0)
    p = Phi.shape[1]
    result = RESULTS.where(sol.rank < p, RESULTS.rank_deficient, RESULTS.successful)
    result = RESULTS.where(n_samples >= p, result, RESULTS.not_enough_samples)
    residual = rel(err[:, :n], harm[:, :n])
    # A sine at the wrong frequency (or a record far from steady state) leaves most of the
    # signal in the residual: its amplitudes must not reach an identification.
    result = RESULTS.where(
        (result == RESULTS.successful) & (residual > max_residual),
        RESULTS.inconsistent_fit,
        result,
    )
    result = RESULTS.where(finite(Y, record.f, t), result, RESULTS.nonfinite_data)
    stats = {
        "residual": residual,
        "force_residual": rel(err[:, n:], harm[:, n:]),
        "settle": jnp.asarray(settle, dtype=t.dtype),
        "n_samples": n_samples,
        "condition_number": sol.condition_number,
    }
    return HarmonicAmplitudes(
        omega=jnp.asarray(omega, dtype=t.dtype),
        force_sin=theta[0, n:],
        force_cos=theta[1, n:],
        response_sin=theta[0, :n],
        response_cos=theta[1, :n],
        quantity=quantity,
        B=record.B,
        result=result,
        stats=stats,
    )


def _stack(records: Sequence[TimeRecord]) -> TimeRecord:
    structs = {jax.tree.structure(rec) for rec in records}
    shapes = {tuple(leaf.shape for leaf in jax.tree.leaves(rec)) for rec in records}
    if len(structs) != 1 or len(shapes) != 1:
        raise ValueError(
            "The K records must have the same length and the same measured quantities to "
            "be fitted together; resample them to a common grid (or use `weights`) first."
        )
    return jax.tree.map(lambda *xs: jnp.stack(xs), *records)


def _check_sampling(t, omega, settle) -> None:
    t, omega = np.atleast_2d(t), np.atleast_1d(omega)
    settle = np.broadcast_to(settle, omega.shape)
    for tk, wk, sk in zip(t, omega, settle, strict=True):
        kept = tk[tk >= tk[0] + sk]
        # The typical spacing: a single gap (samples skipped while settling) is no alias.
        if kept.size >= 2 and wk * np.median(np.diff(kept)) >= np.pi:
            raise ValueError(
                f"The record at omega = {wk:.6g} rad/s is sampled too coarsely after settling "
                "(omega * dt >= pi: the sine aliases); sample several times per period."
            )


def harmonic_amplitudes(
    record,
    omega,
    *,
    quantity: str = UNSET,
    settle=None,
    model: AbstractModel | None = None,
    tol: float = DEFAULT_SETTLE_TOL,
    detrend: int | None = 1,
    max_residual: float = 0.25,
    throw: bool = True,
    kind: str = UNSET,
) -> HarmonicAmplitudes:
    r"""Steady-state amplitudes (Eq. 23) of sampled records by least-squares projection.

    After discarding the settling interval $[t_0, t_0 + t_s)$, each response channel and
    each force channel is fitted, in the least-squares sense over the remaining samples, by
    $y(t) \approx A \sin\omega t + B \cos\omega t + \sum_{d \le \text{detrend}} c_d \tau^d$
    (time t as in the record, so phases refer to t = 0 like the excitation's; $\tau$ is
    time scaled to [-1, 1] over the window). The polynomial absorbs sensor offsets and the
    rigid-body drift of a free-free structure (a constant plus a linear term in x). What
    the fit leaves, relative to the harmonic part, is reported as `stats["residual"]`:
    near round-off when the record really is in steady state.

    **Arguments:**

    - `record`: a [`jaxvib.TimeRecord`][] with the force `f` and the response `quantity`
      (x or a); or K such records (a sequence, or one record whose arrays carry a leading
      axis K, such as `jax.vmap(simulate)` returns), one per frequency.
    - `omega`: the known excitation frequency (rad/s); (K,) for K records.
    - `quantity`: `"x"` (fit x, default) or `"a"` (fit a). (`kind="displacement"` /
      `"acceleration"` is the deprecated spelling.)
    - `settle`: seconds to discard from the start of each record. Default: the model's
      [`jaxvib.settling_time`][] (`tol`) when `model` is given, else 0 (use everything and
      read the residual).
    - `model`: the (nominal) structure, used only for the default `settle`.
    - `tol`: transient tolerance for the default settling time.
    - `detrend`: degree of the polynomial fitted beside the harmonic (None: none).
    - `throw`: raise when a fit failed (`IdentificationError` outside jit, naming the
      records; an equinox runtime error inside); with `throw=False` the code is in
      `result` (use this under `jax.vmap`).
    - `max_residual`: a record whose response residual (`stats["residual"]`, relative to
      its harmonic part) exceeds this gets `RESULTS.inconsistent_fit` (the sine at
      `omega` does not describe it: wrong frequency, or far from steady state), and
      `.record` refuses it. Measurement noise of relative level rho gives about rho.

    **Returns:** a [`jaxvib.HarmonicAmplitudes`][]; `.record` is the
    [`jaxvib.SteadyStateRecord`][] for `identify`. Pure JAX: jit-, vmap- and grad-able.

    **Example:**

    ```python
    omega = jnp.arange(30) * 0.01 + 0.6
    S, C = jaxvib.harmonic_forces(30, model.r)
    tests = eqx.filter_vmap(jaxvib.Harmonic)(jnp.hypot(S, C), omega, jnp.arctan2(C, S))
    t_s = jaxvib.settling_time(model)  # start sampling once the transient has decayed
    ts = jnp.concatenate([jnp.zeros(1), t_s + jnp.linspace(0.0, 20.0, 41)])
    records = eqx.filter_vmap(lambda e: jaxvib.simulate(model, e, ts))(tests)
    amps = jaxvib.harmonic_amplitudes(records, omega, model=model)
    jaxvib.identify(amps.record, jaxvib.ConfigurationSpace())
    ```
    """
    q = quantity_arg(quantity, kind, where="harmonic_amplitudes")
    if detrend is not None and (not isinstance(detrend, int | np.integer) or detrend < 0):
        raise ValueError(f"`detrend` must be None or a non-negative integer, got {detrend!r}.")
    if isinstance(record, Sequence) and not isinstance(record, str):
        if len(record) == 0 or not all(isinstance(rr, TimeRecord) for rr in record):
            raise TypeError("`record` must be a TimeRecord or a non-empty sequence of them.")
        record = _stack(record)
    if not isinstance(record, TimeRecord):
        raise TypeError(f"`record` must be a TimeRecord, got {type(record).__name__}.")
    if record.f is None:
        raise ValueError(
            "`record` needs the measured force `f`: the amplitudes S_k, C_k are fitted from it."
        )
    if getattr(record, q) is None:
        raise ValueError(
            f"quantity={q!r} fits `{q}`, which the record lacks; pass the quantity it measured."
        )
    batched = record.t.ndim == 2
    omega = as_float(omega, "omega")
    if batched and omega.shape != record.t.shape[:1]:
        raise ValueError(
            f"`omega` must hold one frequency per record ({record.t.shape[0]}), got shape "
            f"{omega.shape}."
        )
    if not batched and omega.ndim != 0:
        raise ValueError(f"`omega` must be a scalar for one record, got shape {omega.shape}.")
    if concrete(omega) and bool(np.any(np.asarray(omega) <= 0)):
        raise ValueError("`omega` must be positive (rad/s).")
    if settle is None:
        settle = 0.0 if model is None else settling_time(model, tol)
    settle = as_float(settle, "settle")
    if settle.ndim > (1 if batched else 0):
        raise ValueError(f"`settle` must be a scalar or one value per record, got {settle.shape}.")
    if concrete(settle) and bool(np.any(np.asarray(settle) < 0)):
        raise ValueError(f"`settle` must be non-negative seconds, got {settle}.")
    if concrete(omega) and concrete(record.t) and concrete(settle):
        _check_sampling(np.asarray(record.t), np.asarray(omega), np.asarray(settle))
    if not (isinstance(max_residual, int | float) and max_residual > 0):
        raise ValueError(f"`max_residual` must be a positive number, got {max_residual!r}.")
    amps = _fit(record, omega, settle, q, detrend, jnp.asarray(float(max_residual)))
    if throw:
        amps = _raise_if_failed(amps)
    return amps


def _raise_if_failed(amps: HarmonicAmplitudes) -> HarmonicAmplitudes:
    if not concrete(amps.result):
        return error_if_failed(amps, amps.result)
    # An inconsistent fit (wrong frequency, far from steady state) is not raised: its
    # amplitudes are returned with the code, and `.record` refuses them.
    ok = (amps.result == RESULTS.successful) | (amps.result == RESULTS.inconsistent_fit)
    bad = np.flatnonzero(~np.atleast_1d(np.asarray(ok)))
    if bad.size:
        raise IdentificationError(
            f"harmonic_amplitudes: the amplitude fit failed for record(s) "
            f"{', '.join(str(b) for b in bad)}: {message(amps.result)} Check `settle` and the "
            "record length (or pass throw=False and read `result`)."
        )
    return amps


@eqx.filter_jit
def _fit(record, omega, settle, quantity, detrend, max_residual):
    fit = lambda rec, w, s: _one(rec, w, quantity, s, detrend, max_residual)
    if record.t.ndim == 2:
        return jax.vmap(fit, in_axes=(0, 0, 0 if settle.ndim else None))(record, omega, settle)
    return fit(record, omega, settle)
