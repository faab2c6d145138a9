r"""Identified models to and from python-control and scipy.signal.

The state is $z = [x; \dot x]$ and Eq. (13) gives
$\dot z = A z + B f$ with $A = \begin{bmatrix}0 & I\\ -M^{-1}K & -M^{-1}C\end{bmatrix}$,
$B = \begin{bmatrix}0\\ D_1\end{bmatrix}$. Outputs pick displacement ($C = [I\ 0]$),
velocity ($[0\ I]$) or acceleration ($[-M^{-1}K\ \ -M^{-1}C]$, $D = D_1$). Discrete-time
systems are the exact zero-order-hold sampling (the input held over each step, as
[`jaxvib.ZeroOrderHold`][] simulates).

The conversions use numpy/scipy on concrete arrays (they are not JAX transforms); the
`control` extra installs python-control (and scipy).
"""

import numpy as np

from ._formats._common import need
from ._model import AbstractModel, StateSpaceModel


def _matrices(model: AbstractModel, outputs):
    model = getattr(model, "model", model)  # an Identification
    if not isinstance(model, AbstractModel):
        raise TypeError(
            f"`model` must be a jaxvib model or Identification, got {type(model).__name__}."
        )
    A, B = (np.asarray(m) for m in model.state_space())
    n, r = A.shape[0] // 2, B.shape[1]
    outputs = (outputs,) if isinstance(outputs, str) else tuple(outputs)
    Cs, Ds, names = [], [], []
    for q in outputs:
        if q == "x":
            C, D = np.hstack([np.eye(n), np.zeros((n, n))]), np.zeros((n, r))
        elif q == "v":
            C, D = np.hstack([np.zeros((n, n)), np.eye(n)]), np.zeros((n, r))
        elif q == "a":
            C, D = A[n:], B[n:]
        else:
            raise ValueError(f"`outputs` must name some of 'x', 'v', 'a', got {q!r}.")
        Cs.append(C)
        Ds.append(D)
        names += [f"{q}{i + 1}" for i in range(n)]
    if not Cs:
        raise ValueError("`outputs` must name at least one of 'x', 'v', 'a'.")
    return A, B, np.vstack(Cs), np.vstack(Ds), names


def _zoh(A, B, dt):
    from scipy.linalg import expm

    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"`dt` must be a positive sample time (s), got {dt!r}.")
    k, r = A.shape[0], B.shape[1]
    E = expm(np.block([[A, B], [np.zeros((r, k)), np.zeros((r, r))]]) * dt)
    return E[:k, :k], E[:k, k:]


def to_control(model, *, outputs=("x",), dt=None):
    r"""The model as a python-control `StateSpace`, continuous time, or sampled with a zero-
    order hold when `dt` (s) is given.

    **Arguments:** `model`: a jaxvib model or `Identification`; `outputs`: which of
    `"x"`, `"v"`, `"a"` to stack as outputs (default displacements); `dt`: sample time.

    **Returns:** `control.StateSpace` with named states (`x1..xn, v1..vn`), inputs
    (`f1..fr`) and outputs (`x1..`, `v1..`, `a1..`).

    **Example:** `sys = jv.to_control(sol, outputs=("x", "a"), dt=0.01)`
    """
    ct = need("control", "Conversion to python-control")
    A, B, C, D, names = _matrices(model, outputs)
    n, r = A.shape[0] // 2, B.shape[1]
    kw = dict(
        states=[f"x{i + 1}" for i in range(n)] + [f"v{i + 1}" for i in range(n)],
        inputs=[f"f{j + 1}" for j in range(r)],
        outputs=names,
    )
    if dt is None:
        return ct.ss(A, B, C, D, **kw)
    Ad, Bd = _zoh(A, B, float(dt))
    return ct.ss(Ad, Bd, C, D, float(dt), **kw)


def to_scipy(model, *, outputs=("x",), dt=None):
    """The model as a `scipy.signal.StateSpace` (continuous, or zero-order-hold sampled
    with `dt`); arguments as [`jaxvib.to_control`][]."""
    signal = need("scipy.signal", "Conversion to scipy.signal")
    A, B, C, D, _ = _matrices(model, outputs)
    if dt is None:
        return signal.StateSpace(A, B, C, D)
    Ad, Bd = _zoh(A, B, float(dt))
    return signal.StateSpace(Ad, Bd, C, D, dt=float(dt))


def from_control(sys, *, rtol: float = 1e-8) -> StateSpaceModel:
    r"""A [`jaxvib.StateSpaceModel`][] ($M^{-1}K$, $M^{-1}C$, $D_1$) from a python-control
    (or scipy.signal) state-space system.

    The system must be mechanical of order 2n with n displacement outputs: its first n
    outputs are taken as the displacements, $y = C z$ with $CB = 0$ (a force does not move a
    mass instantly), and the states are changed to $[x; \dot x] = [C; CA]\,z$. A realization
    already in that form ($C = [I\ 0]$) is read as it is. A discrete system (`dt` > 0) is
    first turned back into continuous time by the matrix logarithm of its zero-order-hold
    sampling.

    Raises `ValueError` when the system does not have that structure (wrong size, the
    outputs do not observe the state, $CB \ne 0$).
    """
    A, B, C, D = (np.atleast_2d(np.asarray(getattr(sys, k), dtype=float)) for k in "ABCD")
    k = A.shape[0]
    if k % 2 or A.shape != (k, k):
        raise ValueError(f"`sys` must have an even number of states (2n), got {k}.")
    n = k // 2
    if C.shape[0] < n:
        raise ValueError(
            f"`sys` has {C.shape[0]} outputs; its first n = {n} must be the displacements."
        )
    dt = getattr(sys, "dt", None)
    if dt not in (None, 0, True) and dt:
        from scipy.linalg import logm

        Ac = np.real(logm(A)) / float(dt)
        B = np.linalg.solve(A - np.eye(k), Ac @ B)
        A = Ac
    elif dt is True:
        raise ValueError("`sys` is discrete with an unspecified sample time; give it a dt.")
    Cx = C[:n]
    T = np.vstack([Cx, Cx @ A])
    if np.linalg.cond(T) > 1 / rtol:
        raise ValueError(
            "the first n outputs of `sys` do not observe its state ([C; CA] is singular): they "
            "must be the n displacements."
        )
    scale = max(1.0, np.abs(T @ B).max())
    if np.abs(Cx @ B).max() > rtol * scale:
        raise ValueError(
            "C B is not zero: the first n outputs of `sys` respond instantly to the input, so "
            "they are not displacements of a second-order structure."
        )
    Az = T @ A @ np.linalg.inv(T)
    Bz = T @ B
    return StateSpaceModel(-Az[n:, :n], -Az[n:, n:], Bz[n:])
