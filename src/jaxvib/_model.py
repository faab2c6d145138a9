"""Structural models: M, C, K and the force distribution matrix (Eqs. 1, 10-12)."""

import abc

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Complex, Float

from . import _linalg
from ._checks import (
    as_float,
    check_finite,
    check_positive_definite,
    check_square,
    check_symmetric,
)


def _sort_eigenvalues(lam: Complex[Array, " k"]) -> Complex[Array, " k"]:
    # Ascending |imag| (i.e. damped frequency), conjugates adjacent (negative imag first),
    # then by real part: a deterministic order that users can compare element-wise.
    order = jnp.lexsort((lam.real, lam.imag, jnp.round(jnp.abs(lam.imag), 10)))
    return lam[order]


def _frequencies(w2: Float[Array, " n"]) -> Float[Array, " n"]:
    """sqrt of squared natural frequencies, ascending. Round-off below zero (rigid-body
    modes) gives 0; a clearly negative eigenvalue (an indefinite K: a divergent, statically
    unstable mode) gives NaN, so it cannot pass for a rigid-body mode."""
    w2 = jnp.sort(w2)
    tol = 1e-6 * jnp.max(jnp.abs(w2))
    return jnp.where(w2 < -tol, jnp.nan, jnp.sqrt(jnp.clip(w2, 0.0)))


def _state_matrix(MinvK, MinvC):
    n = MinvK.shape[0]
    return jnp.block([[jnp.zeros((n, n)), jnp.eye(n)], [-MinvK, -MinvC]])


class AbstractModel(eqx.Module):
    """A linear second-order model that can report its eigenvalues.

    Every identified model is one of these, so results from different identifiers compare
    directly. The numerical views (eigenvalues, modes, state space) are compiled once per
    model shape, so eager calls cost one dispatch rather than a compilation per primitive.
    """

    @abc.abstractmethod
    def state_space(self) -> tuple[Float[Array, "2n 2n"], Float[Array, "2n r"]]:
        """The plant matrix A and input matrix B of Eqs. (10)-(12)."""

    @eqx.filter_jit
    def eigenvalues(self) -> Complex[Array, " 2n"]:
        """Damped eigenvalues lambda = -alpha +- j omega_d (rad/s) of the state matrix A,
        sorted by ascending damped frequency, conjugates adjacent."""
        A, _ = self.state_space()
        return _sort_eigenvalues(_linalg.eigvals(A))

    @abc.abstractmethod
    def natural_frequencies(self) -> Float[Array, " n"]:
        """Undamped natural frequencies (rad/s), ascending."""


class StructuralModel(AbstractModel):
    r"""A structure governed by Eq. (1), $M\ddot x + C\dot x + K x = B f$.

    **Arguments:**

    - `M`, `C`, `K`: n x n mass, damping and stiffness matrices. `C=None` means undamped.
    - `B`: n x r force distribution matrix (which DOFs the r force channels drive; the
      paper's $D_1$ of Eq. (12) is $M^{-1}B$). Defaults to the identity: every DOF forced.
    - `symmetric`: check that M, C, K are symmetric (default). Pass False for gyroscopic
      or circulatory systems (M must still be symmetric positive definite).
    - `check`: run the value checks (default). Identified models, whose noisy matrices
      need not be symmetric or definite, are built with `check=False`.

    Raises `ValueError` naming the field when a matrix has the wrong shape, is not finite,
    is not symmetric, or when M is not positive definite. Checks on values are skipped
    under JAX transforms (the values are not known then).

    **Example:**

    ```python
    model = jaxvib.StructuralModel(M=jnp.eye(2), K=jnp.array([[2., -1], [-1, 1]]))
    model.natural_frequencies()
    ```
    """

    M: Float[Array, "n n"]
    C: Float[Array, "n n"]
    K: Float[Array, "n n"]
    B: Float[Array, "n r"]

    def __init__(self, M, C=None, K=None, B=None, *, symmetric: bool = True, check: bool = True):
        M = as_float(M, "M")
        check_square(M, "M")
        n = M.shape[0]
        if n == 0:
            raise ValueError("`M` is empty (0 x 0): a model needs at least one DOF.")
        if K is None:
            raise ValueError("`K` is required: pass the n x n stiffness matrix.")
        K = as_float(K, "K")
        check_square(K, "K", n)
        C = jnp.zeros((n, n)) if C is None else as_float(C, "C")
        check_square(C, "C", n)
        B = jnp.eye(n) if B is None else as_float(B, "B")
        if B.ndim == 1:
            B = B[:, None]
        if B.ndim != 2 or B.shape[0] != n:
            raise ValueError(
                f"`B` must be n x r = {n} x r (one column per force channel), got shape {B.shape}."
            )
        for name, x in (("M", M), ("C", C), ("K", K), ("B", B)):
            if jnp.issubdtype(x.dtype, jnp.complexfloating):
                raise TypeError(f"`{name}` must be real, got dtype {x.dtype}.")
            if check:
                check_finite(x, name)
        if check:
            check_symmetric(M, "M")
            check_positive_definite(M, "M")
            if symmetric:
                check_symmetric(C, "C")
                check_symmetric(K, "K")
        self.M = M
        self.C = C
        self.K = K
        self.B = B

    @property
    def n(self) -> int:
        """Number of degrees of freedom."""
        return self.M.shape[0]

    @property
    def r(self) -> int:
        """Number of force channels."""
        return self.B.shape[1]

    @eqx.filter_jit
    def mass_solve(self, y: Float[Array, "n ..."]) -> Float[Array, "n ..."]:
        """$M^{-1} y$ by an LU solve (no explicit inverse). LU rather than Cholesky, so that
        identified models whose noisy or reduced-order M is not positive definite still
        give finite state-space matrices and eigenvalues."""
        return _linalg.solve(self.M, y)

    @eqx.filter_jit
    def state_space(self) -> tuple[Float[Array, "2n 2n"], Float[Array, "2n r"]]:
        """A and B of Eqs. (10)-(12): A = [[0, I], [-M^-1 K, -M^-1 C]], B = [0; M^-1 B]."""
        n = self.n
        # One LU factorisation of M for all three.
        MinvK, MinvC, D1 = jnp.split(
            self.mass_solve(jnp.concatenate([self.K, self.C, self.B], axis=1)), [n, 2 * n], axis=1
        )
        return _state_matrix(MinvK, MinvC), jnp.concatenate([jnp.zeros((n, self.r)), D1])

    @eqx.filter_jit
    def modes(self) -> tuple[Float[Array, " n"], Float[Array, "n n"]]:
        r"""Undamped modes: `(omega, E)` with $E^T M E = I$ and
        $E^T K E = \mathrm{diag}(\omega^2)$ (Eqs. 34-35), omega ascending in rad/s.
        Rigid-body modes have omega = 0."""
        L = _linalg.cholesky(self.M)
        Kt = _linalg.solve_lower(L, _linalg.solve_lower(L, self.K).T)
        w2, V = _linalg.eigh((Kt + Kt.T) / 2)
        E = _linalg.solve_upper(L.T, V)
        return jnp.sqrt(jnp.clip(w2, 0.0)), E

    @eqx.filter_jit
    def natural_frequencies(self) -> Float[Array, " n"]:
        """Undamped natural frequencies sqrt(eig(K, M)) in rad/s, ascending.

        Through the symmetric-definite eigenproblem when M is positive definite and K
        symmetric; otherwise (circulatory `symmetric=False` models, identified models) from
        the real parts of eig(M^-1 K), never from the symmetric part of K. An eigenvalue
        clearly below zero (indefinite K: a divergent mode) gives NaN, not 0; rigid-body
        modes (zero up to round-off) give 0."""
        L = _linalg.cholesky(self.M)
        Kt = _linalg.solve_lower(L, _linalg.solve_lower(L, self.K).T)
        w2_sym = _linalg.eigh((Kt + Kt.T) / 2)[0]
        w2_gen = _linalg.eigvals(self.mass_solve(self.K)).real
        scale = jnp.max(jnp.abs(self.K))
        symmetric = jnp.max(jnp.abs(self.K - self.K.T)) <= 1e-10 * scale
        use_sym = symmetric & jnp.all(jnp.isfinite(w2_sym))
        return _frequencies(jnp.where(use_sym, w2_sym, w2_gen))

    @eqx.filter_jit
    def complex_modes(self) -> tuple[Complex[Array, " 2n"], Complex[Array, "2n 2n"]]:
        """Damped eigenvalues and state-space eigenvectors [a; lambda a] (Eq. 56), sorted as
        `eigenvalues()`. Eigenvectors are scaled to unit 2-norm."""
        A, _ = self.state_space()
        lam, V = _linalg.eig(A)
        order = jnp.lexsort((lam.real, lam.imag, jnp.round(jnp.abs(lam.imag), 10)))
        return lam[order], V[:, order]

    @eqx.filter_jit
    def damping_ratios(self) -> Float[Array, " 2n"]:
        """zeta = -Re(lambda)/|lambda| for each eigenvalue, in the order of `eigenvalues()`."""
        lam = self.eigenvalues()
        return -lam.real / jnp.abs(lam)


class StateSpaceModel(AbstractModel):
    r"""The model identified in state space, Eq. (13):
    $\ddot x = -M^{-1}K x - M^{-1}C \dot x + D_1 f$.

    **Fields:** `MinvK` ($M^{-1}K$), `MinvC` ($M^{-1}C$), `D1` ($M^{-1}B$, n x r).
    """

    MinvK: Float[Array, "n n"]
    MinvC: Float[Array, "n n"]
    D1: Float[Array, "n r"]

    def __init__(self, MinvK, MinvC, D1):
        self.MinvK = as_float(MinvK, "MinvK")
        check_square(self.MinvK, "MinvK")
        n = self.MinvK.shape[0]
        if n == 0:
            raise ValueError("`MinvK` is empty (0 x 0): a model needs at least one DOF.")
        self.MinvC = as_float(MinvC, "MinvC")
        check_square(self.MinvC, "MinvC", n)
        D1 = as_float(D1, "D1")
        if D1.ndim == 1:
            D1 = D1[:, None]
        if D1.shape[0] != n:
            raise ValueError(f"`D1` must have {n} rows to match MinvK, got shape {D1.shape}.")
        self.D1 = D1

    @classmethod
    def from_structural(cls, model: StructuralModel) -> "StateSpaceModel":
        """The state-space view of a `StructuralModel`, for comparing with identified ones."""
        return cls(model.mass_solve(model.K), model.mass_solve(model.C), model.mass_solve(model.B))

    @eqx.filter_jit
    def state_space(self) -> tuple[Float[Array, "2n 2n"], Float[Array, "2n r"]]:
        n, r = self.D1.shape
        return _state_matrix(self.MinvK, self.MinvC), jnp.concatenate([jnp.zeros((n, r)), self.D1])

    @eqx.filter_jit
    def natural_frequencies(self) -> Float[Array, " n"]:
        """sqrt of the eigenvalues of M^-1 K (real parts), ascending; NaN for a clearly
        negative one (a divergent mode), 0 for rigid-body modes."""
        return _frequencies(_linalg.eigvals(self.MinvK).real)
