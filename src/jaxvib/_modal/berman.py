"""Berman's mass update (Eq. 38) and the matching stiffness update."""

import jax.numpy as jnp

from .. import _linalg
from .._checks import UNSET, as_float, check_square, renamed
from .._model import StructuralModel
from .._solution import RESULTS, Identification, raise_if_failed


def berman_update(
    known_mass=UNSET, modes=None, omega=None, *, K_A=None, throw: bool = True, M_A=UNSET
) -> Identification:
    r"""Berman's "nearest neighbour" mass update, Eq. (38), and the matching stiffness.

    The measured modes E are normalised to the a priori mass, $e_i^T M_A e_i = 1$ (Eq. 36);
    with $m_a = E^T M_A E$,

    $$\Delta M = M_A E\, m_a^{-1}(I - m_a)\, m_a^{-1} E^T M_A,\qquad M = M_A + \Delta M,$$

    the smallest change (in $\|M_A^{-1/2}\Delta M M_A^{-1/2}\|$) with $E^T M E = I$. The
    stiffness is then updated to satisfy $E^T K E = [\omega^2]$ (Eq. 34b) by Wei's formula
    (needs `K_A`) for k < n modes; for square E every stiffness satisfying the
    orthogonality conditions is $K = M E [\omega^2] E^T M$, and that is returned.

    **Caveat (the paper's):** these updates are not unique. They satisfy the necessary, not
    sufficient, orthogonality conditions; a different $M_A$ (or a different norm) gives a
    different M and K, all reproducing the measured modes. The free plus forced method
    ([`jaxvib.FreeForced`][]) removes that freedom with a measured forced response.

    **Arguments:**

    - `known_mass`: (n, n) a priori mass matrix $M_A$ (`M_A=` is the deprecated spelling).
    - `modes`: (n, k) measured real mode shapes (columns, any scaling).
    - `omega`: (k,) measured natural frequencies (rad/s).
    - `K_A`: (n, n) a priori stiffness, needed when k < n.
    - `throw`: raise when the update is not finite (measured modes that are dependent or
      M_A-orthogonal to nothing: `modes_not_independent`); with `throw=False` the code is
      in `result`.

    **Returns:** a [`jaxvib.Identification`][] whose `model` is an (unchecked)
    [`jaxvib.StructuralModel`][] with the updated M and K; `stats`: `mass_change`
    ($\|\Delta M\|_F / \|M_A\|_F$). (`upd.M`, `upd.K` keep working for one release, with
    a DeprecationWarning: use `upd.model.M`.)

    **Example:**

    ```python
    truth, prior = jaxvib.systems.example1(), jaxvib.systems.example1_prior()
    w, E = truth.modes()
    jaxvib.berman_update(prior.M, E, w).model.M    # [[96.67, 6.67], [6.67, 206.67]]
    ```
    """
    M_A = renamed(known_mass, M_A, new="known_mass", old="M_A", where="berman_update")
    if M_A is None or modes is None or omega is None:
        raise TypeError("berman_update needs `known_mass`, `modes` and `omega`.")
    M_A = as_float(M_A, "known_mass")
    check_square(M_A, "known_mass")
    n = M_A.shape[0]
    E = as_float(modes, "modes")
    if E.ndim != 2 or E.shape[0] != n:
        raise ValueError(f"`modes` must be (n, k) = ({n}, k), one column per mode; got {E.shape}.")
    k = E.shape[1]
    omega = as_float(omega, "omega", ndim=1)
    if omega.shape[0] != k:
        raise ValueError(f"`omega` must have one frequency per mode ({k}), got {omega.shape[0]}.")
    if k < n and K_A is None:
        raise ValueError(
            f"With {k} < {n} measured modes the stiffness update needs `K_A`, the a priori "
            "stiffness (Wei's update)."
        )
    # Eq. (36): normalise to the a priori mass.
    E = E / jnp.sqrt(jnp.einsum("ik,ij,jk->k", E, M_A, E))[None, :]
    ma = E.T @ M_A @ E
    G = M_A @ E
    # m_a^-1 (I - m_a) m_a^-1 by two solves (m_a is symmetric).
    core = _linalg.solve(ma, _linalg.solve(ma, jnp.eye(k) - ma).T)
    M = M_A + G @ core @ G.T
    M = (M + M.T) / 2
    ME = M @ E
    K = ME @ (omega[None, :] ** 2 * ME).T
    if k < n:
        K_A = as_float(K_A, "K_A")
        check_square(K_A, "K_A", n)
        P = ME @ E.T  # M E E^T
        K = K_A - P @ K_A - K_A @ P.T + P @ K_A @ P.T + K
    model = StructuralModel(M=M, K=(K + K.T) / 2, check=False)
    ok = jnp.all(jnp.isfinite(M)) & jnp.all(jnp.isfinite(K))
    result = RESULTS.where(ok, RESULTS.successful, RESULTS.modes_not_independent)
    stats = {"mass_change": jnp.linalg.norm(M - M_A) / jnp.linalg.norm(M_A)}
    sol = Identification(model=model, result=result, stats=stats)
    return raise_if_failed(sol, "berman_update") if throw else sol
