"""Forward simulation of Eq. (1): transient (diffrax or exact zero-order hold) and harmonic
steady state."""

import abc

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
from jaxtyping import Array, Float

from . import _linalg
from ._checks import (
    UNSET,
    as_float,
    check_finite,
    check_times,
    concrete,
    quantity_arg,
    renamed,
)
from ._excitation import AbstractExcitation
from ._model import StructuralModel
from ._record import SteadyStateRecord, TimeRecord


class AbstractSimulator(eqx.Module):
    """How `simulate` integrates Eq. (1)."""

    @abc.abstractmethod
    def integrate(
        self, model: StructuralModel, excitation: AbstractExcitation, ts, x0, v0
    ) -> tuple[Float[Array, "m n"], Float[Array, "m n"], Float[Array, "m r"]]:
        """Displacement, velocity and the force *as applied* at the sample times."""


class Diffrax(AbstractSimulator):
    """Adaptive integration with diffrax, stepping onto every sample time (`step_ts`) and
    every discontinuity of the excitation (`jump_ts` from `jump_times`), so bang-bang
    forcing keeps full accuracy: about 1e-13 relative against the exact solution, where
    an integrator told nothing about the switches reaches about 1e-10. Between listed
    jumps the force is evaluated at least 1e-13 of the time scale inside the open
    interval, so round-off in the switching instants cannot put a stage on the wrong side.

    **Arguments:** `solver` (default `diffrax.Dopri8()`), `rtol` (1e-11), `atol` (1e-16:
    effectively a pure relative tolerance, since responses may be tiny in SI units),
    `max_steps` (static; default from the samples, the jumps and ~600 steps per cycle of
    the fastest mode, rounded up to a power of two).
    """

    solver: diffrax.AbstractSolver = diffrax.Dopri8()
    rtol: float = 1e-11
    atol: float = 1e-16
    max_steps: int | None = eqx.field(static=True, default=None)

    def integrate(self, model, excitation, ts, x0, v0):
        # Python floats when the times are known: under an outer jit, even indexing a
        # constant array gives a tracer, and BangBang would then demand max_switches.
        t = np.asarray(ts) if concrete(ts) else ts
        jumps = excitation.jump_times(t[0], t[-1])
        if jumps is not None and jumps.shape[0] == 0:
            jumps = None
        max_steps = self.max_steps
        if max_steps is None:
            max_steps = _default_max_steps(model, ts, jumps)
        return _diffrax_solve(self, model, excitation, ts, x0, v0, jumps, max_steps)


@eqx.filter_jit
def _diffrax_solve(method, model, excitation, ts, x0, v0, jumps, max_steps: int):
    n = model.n
    controller = diffrax.ClipStepSizeController(
        diffrax.PIDController(rtol=method.rtol, atol=method.atol),
        step_ts=ts,
        jump_ts=jumps,
    )
    sol = diffrax.diffeqsolve(
        _TERM,
        method.solver,
        t0=ts[0],
        t1=ts[-1],
        dt0=None,
        y0=jnp.concatenate([x0, v0]),
        args=(
            (_linalg.cholesky(model.M), True),  # (L, lower) for cho_solve
            model.C,
            model.K,
            model.B,
            excitation,
            None if jumps is None else _guard(jumps, ts),
        ),
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=controller,
        max_steps=max_steps,
    )
    ys = sol.ys
    return ys[:, :n], ys[:, n:], excitation.sample(ts)


def _guard(jumps, ts):
    # The solver stops one ulp before a jump and restarts one ulp after it. Whether the
    # excitation, evaluated there, is already on the far side of its own discontinuity
    # depends on how round-off falls (XLA contracts a*b + c into an FMA in one compiled
    # program and not in another), so the force is evaluated a little inside the open
    # interval between listed jumps instead: 1e-13 of the time scale, far below anything
    # the response can resolve but far above round-off in the switching instants.
    scale = jnp.maximum(jnp.max(jnp.abs(ts)), ts[-1] - ts[0])
    return jnp.sort(jumps), 1e-13 * scale


def _force(exc, t, guard):
    if guard is None:
        return exc(t)
    jumps, margin = guard
    i = jnp.searchsorted(jumps, t)  # jumps[i-1] < t <= jumps[i]
    lo = jnp.where(i > 0, jumps[jnp.maximum(i - 1, 0)] + margin, -jnp.inf)
    hi = jnp.where(i < jumps.shape[0], jumps[jnp.minimum(i, jumps.shape[0] - 1)] - margin, jnp.inf)
    return exc(jnp.minimum(jnp.maximum(t, lo), hi))


def _field(t, y, args):
    # Module level (not a closure) so that diffeqsolve's compilation cache is hit by every
    # call with the same shapes: a fresh closure per call would recompile each time.
    (L, lower), C, K, B, exc, guard = args
    n = K.shape[0]
    x, v = y[:n], y[n:]
    acc = jsl.cho_solve((L, lower), B @ _force(exc, t, guard) - C @ v - K @ x)
    return jnp.concatenate([v, acc])


_TERM = diffrax.ODETerm(_field)


# Default upper bound on adaptive steps (about a minute of Dopri8 on a small model); a
# larger need is an error that names the mode, not an hours-long run.
STEP_BUDGET = 2**24


def _default_max_steps(model, ts, jumps) -> int:
    # A generous bound: the samples and jumps (each forces a step) plus ~600 steps per cycle
    # of the fastest mode over the span; rounded up to a power of two so that similar
    # problems share one compilation. Falls back to 2**20 extra when values are traced.
    extra = 0 if jumps is None else int(jumps.shape[0])
    base = 4 * (int(ts.shape[0]) + extra) + 4096
    if all(concrete(q) for q in (model.M, model.C, model.K, ts)):
        # numpy, not model.state_space(): under jit even constant inputs give traced outputs.
        M, C, K = (np.asarray(q) for q in (model.M, model.C, model.K))
        n = M.shape[0]
        A = np.block(
            [[np.zeros((n, n)), np.eye(n)], [-np.linalg.solve(M, K), -np.linalg.solve(M, C)]]
        )
        wmax = float(np.max(np.abs(np.linalg.eigvals(A))))
        t = np.asarray(ts)
        span = float(t[-1] - t[0])
        cycles = wmax * span / (2 * np.pi)
        steps = base + 600 * cycles
        if steps > STEP_BUDGET:
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.diag(K) / np.diag(M)
            i = int(np.nanargmax(np.abs(ratio))) if np.any(np.isfinite(ratio)) else 0
            raise ValueError(
                f"simulate: the fastest eigenvalue of the model, |lambda| = {wmax:.4g} rad/s "
                f"({wmax / (2 * np.pi):.4g} Hz; largest K[i,i]/M[i,i] = {ratio[i]:.3g} at DOF "
                f"{i + 1}), makes {cycles:.3g} cycles over the {span:.4g} s record: about "
                f"{steps:.3g} adaptive steps, beyond the budget of {STEP_BUDGET:.3g} "
                "(a run of hours or more). Use simulator=ZeroOrderHold() (exact for piecewise-constant "
                "forces; its cost does not grow with frequency), a shorter record, or rescale "
                "units (e.g. masses in g, time in ms) so that the modes of interest are "
                "moderate; Diffrax(max_steps=N) sets the budget explicitly."
            )
        steps = int(steps)
    else:
        steps = base + 2**20
    return 1 << (steps - 1).bit_length()


class ZeroOrderHold(AbstractSimulator):
    r"""Exact discrete-time solution for piecewise-constant input on a uniform grid.

    The force held on $[t_j, t_{j+1})$ is the excitation's value at the interval midpoint
    (so a rectangular wave switching on sample instants is reproduced exactly); then
    $g_{j+1} = \Phi g_j + \Gamma u_j$ with $[\Phi, \Gamma] $ from the matrix exponential of
    $[[A, B], [0, 0]]\,\Delta t$, stepped by `lax.scan`. The recorded `f` is the held value.
    Exact up to round-off for such inputs, and a fast path for long records.
    """

    def integrate(self, model, excitation, ts, x0, v0):
        n = model.n
        if concrete(ts):
            d = np.diff(np.asarray(ts))
            if not np.allclose(d, d[0], rtol=1e-9, atol=0):
                raise ValueError(
                    "`ts` must be uniformly spaced for ZeroOrderHold(); resample or use Diffrax()."
                )
        dt = ts[1] - ts[0]
        A, Bss = model.state_space()
        u = excitation.sample(ts + dt / 2)
        gs = _zoh_scan(A, Bss, dt, u, jnp.concatenate([x0, v0]))
        if concrete(gs) and concrete(A) and not bool(jnp.all(jnp.isfinite(gs))):
            scale = float(np.max(np.abs(np.linalg.eigvals(np.asarray(A)))) * float(dt))
            grow = float(np.max(np.real(np.linalg.eigvals(np.asarray(A)))) * float(ts[-1] - ts[0]))
            raise ValueError(
                "ZeroOrderHold(): the simulated response is not finite (not a problem with "
                f"any data): |eigenvalue| x dt = {scale:.3g} and max Re(eigenvalue) x "
                f"duration = {grow:.3g}. "
                + (
                    "The model is unstable and the response overflows float64; shorten the "
                    "record or check the sign of K and C."
                    if grow > 700
                    else "Rescale the model (e.g. masses in g instead of kg, or time in ms) "
                    "so that |eigenvalue| x dt is moderate."
                )
            )
        return gs[:, :n], gs[:, n:], u


# `_linalg.expm_wide` scales and squares up to 64 times in float64, for |A dt| up to about
# 5.4 * 2**64 (JAX's default of 16 squarings returns NaN beyond about 3.5e5, e.g. a stiff or
# tiny-mass model).
_EXTREME = 1e3


def _discretise(A, Bss, dt):
    """Phi = exp(A dt) and Gamma = int_0^dt exp(A s) ds Bss from one matrix exponential of
    [[A, Bss], [0, 0]] dt.

    A = [[0, I], [-M^-1 K, -M^-1 C]] is balanced first by the similarity
    diag(I, w I) with w = sqrt(max |M^-1 K|) (velocities in units of w x displacement), and
    the input columns are scaled to the norm of A: a stiff or tiny-mass model then costs a
    few more squarings but keeps its accuracy (1e-7 relative against a 60-digit reference
    at |A dt| = 1e10, where the unbalanced exponential is off by 1e-3 and JAX's default of
    16 squarings returns NaN)."""
    n2, r = Bss.shape
    n = n2 // 2
    # Only at extreme scales (|A dt| or |B dt| above _EXTREME): ordinary models keep d = 1
    # and s = 1, for which the scalings below are exact, so their results are unchanged.
    norm1 = lambda X: jnp.max(jnp.sum(jnp.abs(X), axis=0))  # noqa: E731
    extreme = (norm1(A) * jnp.abs(dt) > _EXTREME) | (norm1(Bss) * jnp.abs(dt) > _EXTREME)
    w2 = jnp.max(jnp.abs(A[n:, :n])) if n2 % 2 == 0 else jnp.asarray(0.0)
    w = jnp.where(extreme, jnp.sqrt(jnp.where(w2 > 0, w2, 1.0)), 1.0)
    d = jnp.concatenate([jnp.ones(n), jnp.full(n2 - n, w)])
    Ab = A / d[:, None] * d[None, :]
    Bb = Bss / d[:, None]
    na, nb = norm1(Ab), norm1(Bb)
    s = jnp.where(extreme & (nb > 0) & (na > 0), na / jnp.where(nb > 0, nb, 1.0), 1.0)
    aug = jnp.zeros((n2 + r, n2 + r)).at[:n2, :n2].set(Ab)
    aug = aug.at[:n2, n2:].set(Bb * s)
    E = _linalg.expm_wide(aug * dt)
    Phi = E[:n2, :n2] * d[:, None] / d[None, :]
    Gam = E[:n2, n2:] * (d[:, None] / s)
    return Phi, Gam


@jax.jit
def _zoh_scan(A, Bss, dt, u, g0):
    Phi, Gam = _discretise(A, Bss, dt)

    def step(g, uj):
        return Phi @ g + Gam @ uj, g

    _, gs = jax.lax.scan(step, g0, u)
    return gs


def simulate(
    model: StructuralModel,
    excitation: AbstractExcitation,
    ts,
    *,
    x0=None,
    v0=None,
    simulator: AbstractSimulator = UNSET,
    method: AbstractSimulator = UNSET,
) -> TimeRecord:
    r"""Transient response of Eq. (1), $M\ddot x + C\dot x + Kx = B f(t)$, sampled at `ts`.

    The acceleration comes from the equation of motion at each sample (not from
    differencing), so a noise-free record satisfies Eq. (2) to integration accuracy.

    **Arguments:**

    - `model`: a [`jaxvib.StructuralModel`][].
    - `excitation`: any excitation with `model.r` channels (an `Impulse` adds
      $M^{-1}BJ$ to the initial velocity).
    - `ts`: (m,) increasing sample times; the simulation starts at `ts[0]`.
    - `x0`, `v0`: initial displacement and velocity (default zero).
    - `simulator`: `Diffrax()` (default, adaptive, any excitation) or `ZeroOrderHold()`.
      (`method=` is the deprecated spelling.)

    **Returns:** a [`jaxvib.TimeRecord`][] with `t, x, v, a, f, B`.

    **Example:**

    ```python
    model = jaxvib.systems.spring_mass_chain()
    rec = jaxvib.simulate(model, jaxvib.Harmonic(jnp.ones(8), 0.5), jnp.linspace(0, 200, 2001))
    ```
    """
    simulator = renamed(
        simulator, method, new="simulator", old="method", where="simulate", default=Diffrax()
    )
    if not isinstance(simulator, AbstractSimulator):
        raise TypeError(
            "`simulator` must be jaxvib.Diffrax(...) or jaxvib.ZeroOrderHold(), got "
            f"{type(simulator).__name__}."
        )
    if not isinstance(model, StructuralModel):
        raise TypeError(f"`model` must be a StructuralModel, got {type(model).__name__}.")
    if not isinstance(excitation, AbstractExcitation):
        raise TypeError(
            f"`excitation` must be a jaxvib excitation (Harmonic, BangBang, ...), got "
            f"{type(excitation).__name__}."
        )
    if excitation.r != model.r:
        raise ValueError(
            f"`excitation` has {excitation.r} channels but the model has r = {model.r} force "
            "channels (columns of B); match them."
        )
    ts_given = ts
    ts = as_float(ts, "ts", ndim=1)
    if not concrete(ts) and concrete(ts_given):
        # Known times (e.g. a numpy array closed over by an outer jit): integrate on a
        # float64 numpy copy so the step budget and the switching instants stay concrete.
        ts = np.asarray(ts_given, dtype=np.float64)
    check_times(ts, "ts")
    n = model.n
    x0 = jnp.zeros(n) if x0 is None else as_float(x0, "x0", ndim=1)
    v0 = jnp.zeros(n) if v0 is None else as_float(v0, "v0", ndim=1)
    for name, val in (("x0", x0), ("v0", v0)):
        if val.shape != (n,):
            raise ValueError(f"`{name}` must have shape ({n},), got {val.shape}.")
        check_finite(val, name)
    J = excitation.initial_velocity_impulse()
    if J is not None:
        v0 = v0 + model.mass_solve(model.B @ J)
    x, v, f = simulator.integrate(model, excitation, ts, x0, v0)
    ts = jnp.asarray(ts)
    return TimeRecord(t=ts, x=x, v=v, a=_acceleration(model, x, v, f), f=f, B=model.B)


@eqx.filter_jit
def _acceleration(model, x, v, f):
    return model.mass_solve((f @ model.B.T - v @ model.C.T - x @ model.K.T).T).T


def frequency_response(model: StructuralModel, omega) -> jax.Array:
    r"""Receptance $H(\omega) = (K - \omega^2 M + j\omega C)^{-1} B$, shape (K, n, r)."""
    return _receptance(model, jnp.atleast_1d(as_float(omega, "omega")))


@eqx.filter_jit
def _receptance(model, w):
    Z = (
        model.K[None]
        - (w**2)[:, None, None] * model.M[None]
        + 1j * w[:, None, None] * model.C[None]
    )
    # One frequency at a time (the batched LAPACK kernel can deadlock; see _linalg).
    return jax.vmap(_linalg.solve)(
        Z, jnp.broadcast_to(model.B.astype(Z.dtype), (w.shape[0],) + model.B.shape)
    )


def steady_state(
    model: StructuralModel,
    omega,
    force_sin,
    force_cos=None,
    *,
    quantity: str = UNSET,
    kind: str = UNSET,
) -> SteadyStateRecord:
    r"""Harmonic steady-state amplitudes of Eq. (23) from the complex frequency response.

    For $f = S_k\sin\omega_k t + C_k\cos\omega_k t$, write $f = \mathrm{Re}(F e^{j\omega t})$
    with $F = C_k - jS_k$; then $X = H(\omega_k) F$ and
    $x = A_k\sin\omega_k t + B_k\cos\omega_k t$ with $A_k = -\mathrm{Im}X$,
    $B_k = \mathrm{Re}X$. Acceleration amplitudes are $-\omega_k^2$ times these.

    **Arguments:** `model`; `omega` (K,) rad/s; `force_sin`, `force_cos` (K, r) (cos default
    zero); `quantity` `"x"` (displacement, default) or `"a"` (acceleration); `kind=` with
    `"displacement"`/`"acceleration"` is the deprecated spelling.

    **Returns:** a [`jaxvib.SteadyStateRecord`][].
    """
    omega = as_float(omega, "omega", ndim=1)
    S = as_float(force_sin, "force_sin")
    S = S[:, None] if S.ndim == 1 else S
    Cc = jnp.zeros_like(S) if force_cos is None else as_float(force_cos, "force_cos")
    Cc = Cc[:, None] if Cc.ndim == 1 else Cc
    if S.shape != (omega.shape[0], model.r) or Cc.shape != S.shape:
        raise ValueError(
            f"`force_sin`/`force_cos` must be (K, r) = ({omega.shape[0]}, {model.r}), got "
            f"{S.shape} and {Cc.shape}."
        )
    quantity = quantity_arg(quantity, kind, where="steady_state")
    A, Bc = _steady_amplitudes(model, omega, S, Cc, quantity == "a")
    if concrete(A) and concrete(Bc):
        bad = ~(
            np.all(np.isfinite(np.asarray(A)), axis=1) & np.all(np.isfinite(np.asarray(Bc)), axis=1)
        )
        if np.any(bad):
            k = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"steady_state: `omega[{k}]` = {float(omega[k])!r} rad/s is at a resonance of "
                "the model: K - omega^2 M + j omega C is singular there (an undamped natural "
                "frequency), so the steady-state amplitude is unbounded. Add damping (C), or "
                "move the test frequency off the natural frequency."
            )
    return SteadyStateRecord(
        omega=omega,
        force_sin=S,
        force_cos=Cc,
        response_sin=A,
        response_cos=Bc,
        quantity=quantity,
        B=model.B,
    )


@eqx.filter_jit
def _steady_amplitudes(model, omega, S, Cc, acceleration: bool):
    X = jnp.einsum("knr,kr->kn", _receptance(model, omega), Cc - 1j * S)
    A, Bc = -X.imag, X.real
    if acceleration:
        A, Bc = -(omega**2)[:, None] * A, -(omega**2)[:, None] * Bc
    return A, Bc
