import numpy as np

from .._model import StructuralModel


def example1() -> StructuralModel:
    """Example 1 (undamped two-mass system): M = diag(100, 200), K = [[72, -36], [-36, 72]]."""
    return StructuralModel(M=np.diag([100.0, 200.0]), K=np.array([[72.0, -36.0], [-36.0, 72.0]]))


def example1_prior() -> StructuralModel:
    """Example 1's a priori model for Berman's update: M_A = diag(90, 220),
    K_A = [[65, -32], [-32, 79]]."""
    return StructuralModel(M=np.diag([90.0, 220.0]), K=np.array([[65.0, -32.0], [-32.0, 79.0]]))


def example2() -> StructuralModel:
    """Example 2 (damped two-mass system): M = diag(1, 2) (the OCR shows I, but only
    diag(1, 2) reproduces the printed eigenvalues), K = [[5, -4], [-4, 4]],
    C = [[0.4, -0.2], [-0.2, 0.2]]."""
    return StructuralModel(
        M=np.diag([1.0, 2.0]),
        C=np.array([[0.4, -0.2], [-0.2, 0.2]]),
        K=np.array([[5.0, -4.0], [-4.0, 4.0]]),
    )
