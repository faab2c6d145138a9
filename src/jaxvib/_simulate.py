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
        cycles = wmax * float(t[-1] - t[0]) / (2 * np.pi)
        steps = base + int(600 * cycles)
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
        return gs[:, :n], gs[:, n:], u


@jax.jit
def _zoh_scan(A, Bss, dt, u, g0):
    n2, r = Bss.shape
    aug = jnp.zeros((n2 + r, n2 + r)).at[:n2, :n2].set(A)
    aug = aug.at[:n2, n2:].set(Bss)
    E = jsl.expm(aug * dt)
    Phi, Gam = E[:n2, :n2], E[:n2, n2:]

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
