import numpy as np

from .._model import StructuralModel
from ._common import nonnegative, positive

# Unit square, nodes counter-clockwise from the origin; DOFs (u1, v1, u2, v2, ...).
_NODES = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
# Four sides and one diagonal (node 1 to node 3).
_BARS = ((0, 1), (1, 2), (2, 3), (3, 0), (0, 2))
# Default bar dashpots, N s/m: unequal on purpose, so C is not proportional to K or M.
_DEFAULT_DASHPOTS = (2.0, 4.0, 6.0, 8.0, 5.0)


def _assemble(values: np.ndarray) -> np.ndarray:
    A = np.zeros((8, 8))
    for (i, j), e in zip(_BARS, values, strict=True):
        d = _NODES[j] - _NODES[i]
        c = d / np.linalg.norm(d)
        ke = e * np.outer(c, c)
        idx = np.r_[2 * i : 2 * i + 2, 2 * j : 2 * j + 2]
        A[np.ix_(idx, idx)] += np.block([[ke, -ke], [-ke, ke]])
    return A


def plane_truss(m=100.0, k=36.0, dashpots=_DEFAULT_DASHPOTS, *, B=None) -> StructuralModel:
    r"""The free-free plane truss of Fig. 2 (8 DOF).

    A unit square of four pin-jointed nodes with two DOF each, bars on the four sides and
    one diagonal (node 1 to node 3), every bar with axial stiffness k; a lumped mass m on
    every DOF; no supports. The defaults give Table 1, column 2: three rigid-body zeros,
    0.4592, the triple 0.8485 and 1.1086 rad/s.

    **Damping** (not given in the paper; jaxvib's documented choice): an axial dashpot in
    every bar, assembled like the stiffness, with coefficients `dashpots` = (2, 4, 6, 8, 5)
    N s/m for bars (1-2, 2-3, 3-4, 4-1, 1-3). Their unequal ratios to k make C
    non-proportional (C M^-1 K != K M^-1 C); the rigid-body modes stay undamped.

    **Arguments:** `m` (kg, scalar or 8 values), `k` (N/m, scalar or 5 bar values),
    `dashpots` (N s/m, scalar or 5 bar values), `B` (8 x r, default identity).
    """
    m = positive(m, "m", (8,))
    k = positive(k, "k", (5,))
    c = nonnegative(dashpots, "dashpots", (5,))
    return StructuralModel(M=np.diag(m), C=_assemble(c), K=_assemble(k), B=B)
