import numpy as np

from .._model import StructuralModel
from ._common import nonnegative, positive


def _chain_matrix(e: np.ndarray) -> np.ndarray:
    """Assemble element values e_1..e_n of a fixed-free chain: element i joins mass i-1 and
    mass i (element 1 joins the wall and mass 1)."""
    n = e.shape[0]
    D = np.zeros((n, n))
    for i in range(n):
        D[i, i] += e[i]
        if i > 0:
            D[i - 1, i - 1] += e[i]
            D[i - 1, i] -= e[i]
            D[i, i - 1] -= e[i]
    return D


def spring_mass_chain(n: int = 8, m=100.0, k=36.0, c=45.0, *, B=None) -> StructuralModel:
    r"""The spring-mass-damper chain of Fig. 1: n masses, fixed at one end, free at the other.

    $M = m I$, $K = k D$, $C = c D$ with D tridiagonal (2 on the diagonal, 1 in the last
    entry, -1 beside the diagonal). The defaults (m = 100 kg, k = 36 N/m, c = 45 N s/m,
    n = 8) give Table 1, column 1.

    **Arguments:**

    - `n`: number of masses.
    - `m`, `k`, `c`: scalars, or arrays of n values (masses; springs and dashpots, element
      i joining mass i-1 and mass i). Unequal dashpot-to-spring ratios give a
      non-proportionally damped chain.
    - `B`: force distribution (n x r); default the identity (a force on every mass).
    """
    if not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"`n` must be a positive integer number of masses, got {n!r}.")
    m = positive(m, "m", (n,))
    k = positive(k, "k", (n,))
    c = nonnegative(c, "c", (n,))
    return StructuralModel(M=np.diag(m), C=_chain_matrix(c), K=_chain_matrix(k), B=B)
