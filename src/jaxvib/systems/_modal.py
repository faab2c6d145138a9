import numpy as np

from .._model import StructuralModel
from ._common import nonnegative


def model_from_modes(
    omega: np.ndarray, phi_sensors: np.ndarray, phi_actuators: np.ndarray, zeta
) -> StructuralModel:
    r"""Physical-coordinate model of a modal model whose n modes are seen at n sensors.

    With mass-normalised modes $x = \Phi q$ and
    $\ddot q + 2\zeta\omega \dot q + \omega^2 q = \Phi_a^T f$, multiplying by $\Phi^{-T}$
    gives $M = \Phi^{-T}\Phi^{-1}$, $C = \Phi^{-T}[2\zeta\omega]\Phi^{-1}$,
    $K = \Phi^{-T}[\omega^2]\Phi^{-1}$ and $B = \Phi^{-T}\Phi_a^T$ (the identity when the
    actuators sit at the sensors).
    """
    n = omega.shape[0]
    zeta = nonnegative(zeta, "zeta", (n,))
    cond = np.linalg.cond(phi_sensors)
    if not np.isfinite(cond) or cond > 1e8:
        raise ValueError(
            "`sensors` do not observe every mode independently (mode-shape matrix at the "
            f"sensors has condition number {cond:.3g}); move sensors off the modes' nodal lines."
        )
    Pinv = np.linalg.solve(phi_sensors, np.eye(n))
    M = Pinv.T @ Pinv
    C = Pinv.T @ np.diag(2 * zeta * omega) @ Pinv
    K = Pinv.T @ np.diag(omega**2) @ Pinv
    B = np.linalg.solve(phi_sensors.T, phi_actuators.T)
    # Symmetrise away round-off so the model's checks see exactly symmetric matrices.
    sym = lambda a: (a + a.T) / 2
    return StructuralModel(M=sym(M), C=sym(C), K=sym(K), B=B)
