import numpy as np

from .._model import StructuralModel
from ._common import positions, positive
from ._modal import model_from_modes


def _beta_roots(count: int) -> np.ndarray:
    """Roots of cos(b) cosh(b) = -1, written as cos(b) + 1/cosh(b) = 0 (no overflow)."""
    roots = []
    for i in range(1, count + 1):
        b = (i - 0.5) * np.pi  # asymptotic start
        for _ in range(60):
            f = np.cos(b) + 1.0 / np.cosh(b)
            df = -np.sin(b) - np.tanh(b) / np.cosh(b)
            step = f / df
            b -= step
            if abs(step) < 1e-15 * b:
                break
        roots.append(b)
    return np.array(roots)


def cantilever_eigenvalues(n_modes: int = 6, m: float = 2.4, EI: float = 495.0, L: float = 3.0):
    """Natural frequencies beta_i^2 sqrt(EI / (m L^4)) (rad/s) of the clamped-free beam."""
    beta = _beta_roots(n_modes)
    return beta**2 * np.sqrt(EI / (m * L**4))


def _shapes(beta: np.ndarray, s: np.ndarray, m: float, L: float) -> np.ndarray:
    """Mass-normalised clamped-free eigenfunctions at positions s: (len(s), n_modes).

    phi = [cosh bx - cos bx - sigma (sinh bx - sin bx)] / sqrt(m L), written as
    e^{-bx}(1+sigma)/2 + e^{bx}(1-sigma)/2 - cos bx + sigma sin bx, with 1 - sigma computed
    without cancellation (high modes otherwise lose digits to cosh ~ 1e7).
    """
    b = beta[None, :]
    xi = (s / L)[:, None]
    sh, ch = np.sinh(b), np.cosh(b)
    sigma = (ch + np.cos(b)) / (sh + np.sin(b))
    one_minus_sigma = (-np.exp(-b) + np.sin(b) - np.cos(b)) / (sh + np.sin(b))
    bx = b * xi
    phi = (
        np.exp(-bx) * (1 + sigma) / 2
        + np.exp(bx) * one_minus_sigma / 2
        - np.cos(bx)
        + sigma * np.sin(bx)
    )
    return phi / np.sqrt(m * L)


def cantilever_beam(
    n_modes: int = 6,
    *,
    m: float = 2.4,
    EI: float = 495.0,
    L: float = 3.0,
    sensors=None,
    actuators=None,
    zeta=0.01,
) -> StructuralModel:
    r"""The Euler-Bernoulli cantilever of Fig. 3 as an n-DOF modal model.

    The response is built from the first `n_modes` clamped-free eigenfunctions (the paper:
    "six modes participate"); the DOFs are the transverse displacements at `n_modes`
    sensor positions. Natural frequencies $\beta_i^2\sqrt{EI/(mL^4)}$ with
    $\cos\beta\cosh\beta = -1$ are Table 1, column 3.

    **Arguments:**

    - `n_modes`: participating modes (= DOFs).
    - `m` (kg/m), `EI` (N m^2), `L` (m): defaults 2.4, 495, 3.0 (the paper's).
    - `sensors`: positions along the span (m), `n_modes` of them. The paper's figure is
      lost; the default is `n_modes` evenly spaced points ending at the tip,
      L/6, 2L/6, ..., L for six modes.
    - `actuators`: force positions (m); default the sensor positions (then B = I).
    - `zeta`: modal damping ratio(s), default 0.01 for every mode (not given in the paper).
    """
    if not isinstance(n_modes, int | np.integer) or n_modes < 1:
        raise ValueError(f"`n_modes` must be a positive integer, got {n_modes!r}.")
    m, EI, L = (float(positive(v, name)) for v, name in ((m, "m"), (EI, "EI"), (L, "L")))
    if sensors is None:
        sensors = L * np.arange(1, n_modes + 1) / n_modes
    sensors = positions(sensors, "sensors", L, n_modes)
    actuators = sensors if actuators is None else positions(actuators, "actuators", L)
    beta = _beta_roots(n_modes)
    omega = beta**2 * np.sqrt(EI / (m * L**4))
    return model_from_modes(
        omega, _shapes(beta, sensors, m, L), _shapes(beta, actuators, m, L), zeta
    )
