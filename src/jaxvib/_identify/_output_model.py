r"""The output-error model: a parameter vector -> the simulated measured channels.

Shared by [`jaxvib.OutputError`][] (the fit) and [`jaxvib.cramer_rao`][] (the bound), so
both see exactly the same parametrisation, sensors and recursion.

The response to a sampled (zero-order-hold) force is the exact discrete recursion
$g_{j+1} = \Phi g_j + \Gamma u_j$, $g = [x; \dot x]$, with $[\Phi\ \Gamma]$ from one matrix
exponential of $[[A, B], [0, 0]]\Delta t$ per parameter vector, stepped by `lax.scan`; the
measured channels are $x$, $\dot x$ and $\ddot x = -M^{-1}K x - M^{-1}C\dot x + D_1 u$ at
the sensed DOFs. Derivatives with respect to the parameters come from JAX (forward mode
through the scan), never from finite differences.
"""

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import _linalg
from .._model import StateSpaceModel, StructuralModel, _sort_eigenvalues, _state_matrix

QUANTITIES = ("x", "v", "a")


def is_parametrised(obj) -> bool:
    """Duck type of issue 14's parametrised models: `.model(theta)` and nominal `.theta`."""
    return callable(getattr(obj, "model", None)) and hasattr(obj, "theta")


def _triu(n):
    return np.triu_indices(n)


def _sym(vec, n):
    iu = _triu(n)
    S = jnp.zeros((n, n), vec.dtype).at[iu].set(vec)
    return S + S.T - jnp.diag(jnp.diag(S))


class Structure(eqx.Module):
    """Which matrices the parameter vector `theta` holds (private).

    - `"state-space"`: theta = [vec(M^-1 K), vec(M^-1 C), vec(D1)] (row-major), all free.
    - `"structural"`: theta = [triu(C), triu(K)] with the mass `known_mass` and the force
      distribution `B` known (symmetric C and K; the known mass fixes the scale).
    - `"parametrised"`: theta = the physical parameters of `pmodel` (`pmodel.model(theta)`).
    """

    kind: str = eqx.field(static=True)
    n: int = eqx.field(static=True)
    r: int = eqx.field(static=True)
    known_mass: Any = None
    B: Any = None
    pmodel: Any = None

    @property
    def size(self) -> int:
        n, r = self.n, self.r
        if self.kind == "state-space":
            return 2 * n * n + n * r
        if self.kind == "structural":
            return n * (n + 1)
        return int(np.size(self.pmodel.theta))

    @property
    def names(self) -> tuple[str, ...]:
        n, r = self.n, self.r
        ij = [(i, j) for i in range(n) for j in range(n)]
        if self.kind == "state-space":
            return (
                tuple(f"MinvK[{i + 1},{j + 1}]" for i, j in ij)
                + tuple(f"MinvC[{i + 1},{j + 1}]" for i, j in ij)
                + tuple(f"D1[{i + 1},{c + 1}]" for i in range(n) for c in range(r))
            )
        if self.kind == "structural":
            iu = list(zip(*_triu(n), strict=True))
            return tuple(f"C[{i + 1},{j + 1}]" for i, j in iu) + tuple(
                f"K[{i + 1},{j + 1}]" for i, j in iu
            )
        names = getattr(self.pmodel, "names", None)
        if names is None:
            return tuple(f"theta[{k + 1}]" for k in range(self.size))
        return tuple(names)

    def matrices(self, theta):
        """(M^-1 K, M^-1 C, D1) of the parameter vector."""
        n, r = self.n, self.r
        if self.kind == "state-space":
            MinvK = theta[: n * n].reshape(n, n)
            MinvC = theta[n * n : 2 * n * n].reshape(n, n)
            D1 = theta[2 * n * n :].reshape(n, r)
            return MinvK, MinvC, D1
        if self.kind == "structural":
            k = n * (n + 1) // 2
            C, K = _sym(theta[:k], n), _sym(theta[k:], n)
            rhs = jnp.concatenate([K, C, self.B], axis=1)
        else:
            mdl = self.pmodel.model(theta)
            rhs = jnp.concatenate([mdl.K, mdl.C, mdl.B], axis=1)
            return tuple(jnp.split(mdl.mass_solve(rhs), [n, 2 * n], axis=1))
        return tuple(jnp.split(_linalg.solve(self.known_mass, rhs), [n, 2 * n], axis=1))

    def model(self, theta):
        """The identified model: a StateSpaceModel or a StructuralModel (unchecked)."""
        n = self.n
        if self.kind == "state-space":
            return StateSpaceModel(*self.matrices(theta))
        if self.kind == "structural":
            k = n * (n + 1) // 2
            return StructuralModel(
                self.known_mass, _sym(theta[:k], n), _sym(theta[k:], n), self.B, check=False
            )
        return self.pmodel.model(theta)

    def pack(self, model) -> jax.Array:
        """The parameter vector of a model (a StructuralModel, a StateSpaceModel, or for
        parametrised structures a parameter vector or parametrised model)."""
        n = self.n
        if self.kind == "parametrised":
            if is_parametrised(model):
                return jnp.asarray(model.theta, dtype=jnp.float64)
            if isinstance(model, StructuralModel | StateSpaceModel):
                raise TypeError(
                    "`initial=` for a parametrised structure must be a parameter vector or a "
                    "parametrised model, not a matrix model."
                )
            return jnp.asarray(model, dtype=jnp.float64).reshape(-1)
        if self.kind == "state-space":
            if isinstance(model, StructuralModel):
                model = StateSpaceModel.from_structural(model)
            if not isinstance(model, StateSpaceModel):
                raise TypeError(
                    f"`initial=` must be a StructuralModel or StateSpaceModel, got "
                    f"{type(model).__name__}."
                )
            if model.D1.shape != (n, self.r):
                raise ValueError(
                    f"`initial=` has D1 of shape {model.D1.shape}; the data need ({n}, {self.r})."
                )
            return jnp.concatenate([model.MinvK.ravel(), model.MinvC.ravel(), model.D1.ravel()])
        iu = _triu(n)
        if isinstance(model, StructuralModel):
            # Rescale to the known mass: K_est = M_known M_start^-1 K_start (symmetrised).
            MinvK, MinvC = model.mass_solve(model.K), model.mass_solve(model.C)
        elif isinstance(model, StateSpaceModel):
            MinvK, MinvC = model.MinvK, model.MinvC
        else:
            raise TypeError(
                f"`initial=` must be a StructuralModel or StateSpaceModel, got {type(model).__name__}."
            )
        K, C = self.known_mass @ MinvK, self.known_mass @ MinvC
        K, C = (K + K.T) / 2, (C + C.T) / 2
        return jnp.concatenate([C[iu], K[iu]])

    def estimates(self, theta) -> dict[str, jax.Array]:
        """The matrices this structure estimates, by name."""
        if self.kind == "state-space":
            return dict(zip(("MinvK", "MinvC", "D1"), self.matrices(theta), strict=True))
        if self.kind == "structural":
            mdl = self.model(theta)
            return {"C": mdl.C, "K": mdl.K}
        mdl = self.pmodel.model(theta)
        return {"theta": theta, "M": mdl.M, "C": mdl.C, "K": mdl.K}


def make_structure(structure, *, n: int, r: int, known_mass=None, B=None) -> Structure:
    """Resolve the user's `structure=` argument (trace-time checks, clear errors)."""
    if is_parametrised(structure):
        mdl = structure.model(jnp.asarray(structure.theta, dtype=jnp.float64))
        if mdl.n != n:
            raise ValueError(
                f"The parametrised structure has {mdl.n} DOFs but the data/`dofs` imply {n}."
            )
        return Structure("parametrised", mdl.n, mdl.r, pmodel=structure)
    if structure == "state-space":
        return Structure("state-space", n, r)
    if structure == "structural":
        if known_mass is None:
            raise ValueError(
                "structure='structural' needs `known_mass=` (the n x n mass matrix): without "
                "a known mass (or another normalisation) M, C, K are fixed only up to a scale."
            )
        M = jnp.asarray(known_mass, dtype=jnp.float64)
        if M.shape != (n, n):
            raise ValueError(f"`known_mass` must be ({n}, {n}), got {M.shape}.")
        if B is None:
            raise ValueError(
                "structure='structural' needs the force distribution B (from the record's "
                "`B` or the model)."
            )
        B = jnp.asarray(B, dtype=jnp.float64)
        if B.shape != (n, r):
            raise ValueError(f"The force distribution B must be ({n}, {r}), got {B.shape}.")
        return Structure("structural", n, r, known_mass=M, B=B)
    raise ValueError(
        "`structure` must be 'state-space', 'structural' or a parametrised model (with "
        f"`.model(theta)` and `.theta`), got {structure!r}."
    )


class Sensors(eqx.Module):
    """Which quantities at which model DOFs are measured (private); channel order: for each
    quantity in `quantities` (x, v, a order), each DOF in `dofs`."""

    quantities: tuple[str, ...] = eqx.field(static=True)
    dofs: tuple[int, ...] = eqx.field(static=True)

    @property
    def p(self) -> int:
        return len(self.quantities) * len(self.dofs)

    def labels(self) -> tuple[str, ...]:
        return tuple(f"{q} at DOF {d + 1}" for q in self.quantities for d in self.dofs)


def make_sensors(quantities, dofs, n: int) -> Sensors:
    qs = (quantities,) if isinstance(quantities, str) else tuple(quantities)
    bad = [q for q in qs if q not in QUANTITIES]
    if bad or not qs:
        raise ValueError(f"`quantities` must name some of {QUANTITIES}, got {quantities!r}.")
    qs = tuple(q for q in QUANTITIES if q in qs)
    d = tuple(range(n)) if dofs is None else tuple(int(i) for i in np.asarray(dofs).reshape(-1))
    if not d or any(i < 0 or i >= n for i in d) or len(set(d)) != len(d):
        raise ValueError(
            f"`dofs` must be distinct model DOF indices in 0..{n - 1} (0-based), got {dofs!r}."
        )
    return Sensors(qs, d)


def discretise(MinvK, MinvC, D1, dt):
    """[Phi, Gamma] of the exact zero-order hold, from one matrix exponential."""
    n, r = D1.shape
    A = _state_matrix(MinvK, MinvC)
    aug = jnp.zeros((2 * n + r, 2 * n + r), A.dtype)
    aug = aug.at[: 2 * n, : 2 * n].set(A).at[n : 2 * n, 2 * n :].set(D1)
    E = _linalg.expm(aug * dt)
    return E[: 2 * n, : 2 * n], E[: 2 * n, 2 * n :]


def predict(structure: Structure, sensors: Sensors, theta, g0, u, dt):
    """Simulated measured channels (m, p) for held forces u (m, r) and initial state g0."""
    MinvK, MinvC, D1 = structure.matrices(theta)
    n = structure.n
    Phi, Gam = discretise(MinvK, MinvC, D1, dt)

    def step(g, uj):
        return Phi @ g + Gam @ uj, g

    _, G = jax.lax.scan(step, g0, u)
    X, V = G[:, :n], G[:, n:]
    idx = np.asarray(sensors.dofs)
    out = []
    for q in sensors.quantities:
        if q == "x":
            out.append(X[:, idx])
        elif q == "v":
            out.append(V[:, idx])
        else:
            out.append((u @ D1[idx].T) - X @ MinvK[idx].T - V @ MinvC[idx].T)
    return jnp.concatenate(out, axis=1)


def modal_quantities(structure: Structure, theta):
    """Eigenvalues (sorted as `model.eigenvalues()`), and per complex pair the modal
    frequency |lambda| (rad/s) and damping ratio -Re(lambda)/|lambda|."""
    MinvK, MinvC, _ = structure.matrices(theta)
    lam = _sort_eigenvalues(_linalg.eigvals(_state_matrix(MinvK, MinvC)))
    up = lam[1::2]  # conjugates adjacent, negative imaginary part first
    w = jnp.abs(up)
    return lam, w, -up.real / w
