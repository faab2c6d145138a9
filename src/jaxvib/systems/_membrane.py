import numpy as np

from .._model import StructuralModel
from ._common import positive
from ._modal import model_from_modes

# The six modes (m, n) of Table 1, column 4, in the paper's order.
_PAPER_MODES = ((1, 1), (2, 1), (1, 2), (2, 2), (1, 3), (2, 3))


def membrane_frequencies(modes=_PAPER_MODES, *, c: float = 1.0, a: float = 0.15, b: float = 2.0):
    """omega_mn = c pi sqrt((m/a)^2 + (n/b)^2) (rad/s) of the fixed-edge rectangle."""
    mn = np.asarray(modes, dtype=float)
    return c * np.pi * np.sqrt((mn[:, 0] / a) ** 2 + (mn[:, 1] / b) ** 2)


def _shapes(mn: np.ndarray, pts: np.ndarray, a: float, b: float, rho: float) -> np.ndarray:
    # Mass-normalised: (2 / sqrt(rho a b)) sin(m pi x / a) sin(n pi y / b).
    return (
        2.0
        / np.sqrt(rho * a * b)
        * np.sin(np.pi * pts[:, :1] * mn[None, :, 0] / a)
        * np.sin(np.pi * pts[:, 1:] * mn[None, :, 1] / b)
    )


def _points(value, name: str, a: float, b: float, count: int | None) -> np.ndarray:
    p = np.asarray(value, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"`{name}` must be a list of (x, y) points, got shape {p.shape}.")
    if count is not None and p.shape[0] != count:
        raise ValueError(f"`{name}` must hold {count} points (one per mode), got {p.shape[0]}.")
    inside = (p[:, 0] > 0) & (p[:, 0] < a) & (p[:, 1] > 0) & (p[:, 1] < b)
    if not np.all(np.isfinite(p)) or not np.all(inside):
        raise ValueError(f"`{name}` must lie strictly inside the {a} x {b} membrane.")
    return p


def membrane(
    modes=_PAPER_MODES,
    *,
    c: float = 1.0,
    a: float = 0.15,
    b: float = 2.0,
    rho: float = 1.0,
    sensors=None,
    actuators=None,
    zeta=0.01,
) -> StructuralModel:
    r"""The fixed-edge rectangular membrane of Fig. 4 as a modal model.

    $\omega_{mn} = c\pi\sqrt{(m/a)^2 + (n/b)^2}$; the defaults (c = 1, a = 0.15 m, b = 2 m,
    modes (1,1), (2,1), (1,2), (2,2), (1,3), (2,3)) give Table 1, column 4: three closely
    spaced frequencies near 21 rad/s and three near 42 rad/s. The DOFs are transverse
    displacements at one sensor per mode.

    **Arguments:**

    - `modes`: the (m, n) index pairs that participate.
    - `c` (wave speed, m/s), `a`, `b` (side lengths, m), `rho` (areal density, kg/m^2).
    - `sensors`: (x, y) points, one per mode. The paper's figure is lost; the default for
      the six paper modes is the grid x in {a/4, 3a/4}, y in {b/6, b/2, 5b/6}, which
      observes every mode independently.
    - `actuators`: force points; default the sensors (then B = I).
    - `zeta`: modal damping ratio(s), default 0.01 (not given in the paper).
    """
    mn = np.asarray(modes, dtype=float)
    if mn.ndim != 2 or mn.shape[1] != 2 or np.any(mn < 1) or np.any(mn != np.round(mn)):
        raise ValueError("`modes` must be a list of positive integer pairs (m, n).")
    c, a, b, rho = (
        float(positive(v, name)) for v, name in ((c, "c"), (a, "a"), (b, "b"), (rho, "rho"))
    )
    n = mn.shape[0]
    if sensors is None:
        if n != 6:
            raise ValueError("`sensors` must be given when `modes` is not the paper's six modes.")
        xs, ys = (a / 4, 3 * a / 4), (b / 6, b / 2, 5 * b / 6)
        sensors = [(x, y) for y in ys for x in xs]
    sensors = _points(sensors, "sensors", a, b, n)
    actuators = sensors if actuators is None else _points(actuators, "actuators", a, b, None)
    omega = membrane_frequencies(mn, c=c, a=a, b=b)
    return model_from_modes(
        omega, _shapes(mn, sensors, a, b, rho), _shapes(mn, actuators, a, b, rho), zeta
    )
