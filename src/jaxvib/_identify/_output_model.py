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

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import _linalg
from .._checks import concrete
from .._model import StateSpaceModel, StructuralModel, _sort_eigenvalues, _state_matrix
from .._simulate import _force, _guard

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
    - `"parametrised"`: theta = the FREE physical parameters of `pmodel` (those its `free`
      mask marks; all when it has none), the fixed ones held at their nominal values in
      `pmodel.theta` (`pmodel.model(full theta)`).

    The fit's solver steps in `to_unknowns(theta)` coordinates (identity, except for the
    parametrised parameters that `pmodel.positive` marks: log(theta / nominal), so every
    step keeps them positive and the model physical; `from_unknowns` inverts it).
    Covariances, names and standard errors stay in theta.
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
        return int(self._free_index.size)

    # --- the parametrised structure's free mask and positivity ------------------------
    @property
    def _free_index(self) -> np.ndarray:
        free = getattr(self.pmodel, "free", None)
        q = int(np.size(self.pmodel.theta))
        if free is None:
            return np.arange(q)
        return np.flatnonzero(np.asarray(free, dtype=bool))

    @property
    def _all_free(self) -> bool:
        return self._free_index.size == int(np.size(self.pmodel.theta))

    def _nominal(self):
        return jnp.asarray(self.pmodel.theta, dtype=jnp.float64)

    def full_theta(self, theta):
        """All parameters of `pmodel`: the nominal values with the free ones replaced."""
        if self._all_free:
            return theta
        return self._nominal().at[self._free_index].set(theta)

    def _positive(self):
        pos = getattr(self.pmodel, "positive", None)
        if pos is None:
            return None
        return np.asarray(pos, dtype=bool)[self._free_index]

    def to_unknowns(self, theta):
        """The solver's coordinates of a parameter vector (see the class docstring)."""
        pos = None if self.kind != "parametrised" else self._positive()
        if pos is None or not pos.any():
            return theta
        nom = self._nominal()[self._free_index]
        ratio = jnp.where(pos, theta / jnp.where(pos, nom, 1.0), 1.0)
        return jnp.where(pos, jnp.log(jnp.where(ratio > 0, ratio, jnp.nan)), theta)

    def from_unknowns(self, w):
        """Inverse of `to_unknowns`."""
        pos = None if self.kind != "parametrised" else self._positive()
        if pos is None or not pos.any():
            return w
        nom = self._nominal()[self._free_index]
        return jnp.where(pos, nom * jnp.exp(jnp.where(pos, w, 0.0)), w)

    def unknown_scale(self, theta0):
        """Typical size of each solver coordinate of a parametrised structure at the start
        theta0: 1 for log coordinates, else |theta0| (1 where zero)."""
        a = jnp.abs(theta0)
        a = jnp.where(a > 0, a, 1.0)
        pos = self._positive()
        return a if pos is None else jnp.where(pos, 1.0, a)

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
        q = int(np.size(self.pmodel.theta))
        if names is None:
            names = tuple(f"theta[{k + 1}]" for k in range(q))
        return tuple(names[i] for i in self._free_index)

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
            mdl = self.pmodel.model(self.full_theta(theta))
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
        return self.pmodel.model(self.full_theta(theta))

    def pack(self, model) -> jax.Array:
        """The parameter vector of a model (a StructuralModel, a StateSpaceModel, or for
        parametrised structures a parameter vector or parametrised model)."""
        n = self.n
        if self.kind == "parametrised":
            return self._pack_parametrised(model)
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
        mdl = self.model(theta)
        return {"theta": theta, "M": mdl.M, "C": mdl.C, "K": mdl.K}

    def mark_undetermined(self, theta, Fs, uncertainty, tol: float = 1e-14):
        """For a parametrised structure: the parameters that the data do not determine
        (a share above `NULL_SHARE` of the null space of the scaled Fisher matrix `Fs`,
        eigenvalues <= `tol` of the largest, the rank test of the fit) become NaN in
        `theta` and in `uncertainty.theta` / `.std`: reported by name (`explain`), not
        returned as numbers. Other structures: unchanged."""
        if self.kind != "parametrised":
            return theta, uncertainty
        from .._parametrised._rank import NULL_SHARE

        P = self.size
        w, V = _linalg.eigh(Fs)
        null = w <= tol * w[-1]
        share = jnp.sum(jnp.where(null[None, :], V**2, 0.0), axis=1)[:P]
        und = share > NULL_SHARE
        theta = jnp.where(und, jnp.nan, theta)
        std = uncertainty.std.at[:P].set(jnp.where(und, jnp.nan, uncertainty.std[:P]))
        uncertainty = eqx.tree_at(lambda u: (u.theta, u.std), uncertainty, (theta, std))
        return theta, uncertainty

    def _pack_parametrised(self, model) -> jax.Array:
        # A parametrised model (its values at the free positions), a vector of all q
        # parameters, or a vector of the free ones only.
        if isinstance(model, StructuralModel | StateSpaceModel):
            raise TypeError(
                "`initial=` for a parametrised structure must be a parameter vector or a "
                "parametrised model, not a matrix model."
            )
        q, idx = int(np.size(self.pmodel.theta)), self._free_index
        theta = model.theta if is_parametrised(model) else model
        theta = jnp.asarray(theta, dtype=jnp.float64).reshape(-1)
        if theta.shape[0] == q:
            theta = theta[idx] if not self._all_free else theta
        elif theta.shape[0] != idx.size:
            raise ValueError(
                f"`initial=` must hold all {q} parameters or the {idx.size} free ones "
                f"{self.names}, got {theta.shape[0]} values."
            )
        pos = self._positive()
        if pos is not None and concrete(theta):
            vals = np.asarray(theta)
            bad = [nm for nm, v, p in zip(self.names, vals, pos, strict=True) if p and v <= 0]
            if bad:
                raise ValueError(
                    f"`initial=` gives non-positive values to the positive parameters {bad}; "
                    "start them at positive values (or mark them not positive)."
                )
        return theta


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


def check_parametrised_initial(structure, initial) -> None:
    """Construction-time check of a parameter-vector `initial=` for a parametrised
    `structure` (length, positivity), while the values are concrete."""
    if not is_parametrised(structure) or initial is None or not concrete(initial):
        return
    if isinstance(initial, eqx.Module) and not is_parametrised(initial):
        return  # an identifier or a matrix model: checked where it is used
    S = Structure("parametrised", 0, 0, pmodel=structure)
    S._pack_parametrised(initial)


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
    Phi, Gam = discretise(MinvK, MinvC, D1, dt)

    def step(g, uj):
        return Phi @ g + Gam @ uj, g

    _, G = jax.lax.scan(step, g0, u)
    return _channels(sensors, G, u, MinvK, MinvC, D1)


def predict_continuous(
    structure: Structure,
    sensors: Sensors,
    theta,
    g0,
    excitation,
    ts,
    simulator,
    *,
    forward: bool = False,
):
    """Simulated measured channels (m, p) for a continuous excitation f(t), by
    `diffrax.diffeqsolve` of g' = A g + [0; D1] f(t) from g0 at ts[0], saved at the sample
    times `ts`, with the settings of `simulator` (a `jaxvib.Diffrax`: solver, tolerances,
    steps clipped onto the sample times and the excitation's jumps, as `simulate`). The
    accelerations use f at the sample times, as `simulate` records them.

    `forward=True` makes the solve forward-mode differentiable (`diffrax.ForwardMode`:
    `jax.jvp`/`jax.jacfwd`, exact derivatives of the discrete solution); the default
    (`diffrax.RecursiveCheckpointAdjoint`) is reverse-mode differentiable instead."""
    MinvK, MinvC, D1 = structure.matrices(theta)
    n, r = D1.shape
    J = excitation.initial_velocity_impulse()
    if J is not None:  # an impulse at t0 adds M^-1 B J to the velocity (as `simulate`)
        g0 = g0 + jnp.concatenate([jnp.zeros(n), D1 @ J])
    A = _state_matrix(MinvK, MinvC)
    Bss = jnp.concatenate([jnp.zeros((n, r)), D1])
    G = _solve_linear(A, Bss, g0, excitation, ts, simulator, forward)
    return _channels(sensors, G, excitation.sample(ts), MinvK, MinvC, D1)


def _linear_field(t, g, args):
    # Module level (not a closure), so diffrax's compilation cache is shared (as _simulate).
    A, Bss, exc, guard = args
    return A @ g + Bss @ _force(exc, t, guard)


_LINEAR_TERM = diffrax.ODETerm(_linear_field)


def _solve_linear(A, Bss, g0, excitation, ts, simulator, forward: bool):
    """States (m, 2n) at `ts` of g' = A g + Bss f(t), g(ts[0]) = g0 (NaN where diffrax
    fails, e.g. beyond `max_steps`: a result code downstream, never an exception)."""
    jumps = excitation.jump_times(ts[0], ts[-1])
    if jumps is not None and jumps.shape[0] == 0:
        jumps = None
    max_steps = simulator.max_steps
    if max_steps is None:
        # The model is a traced unknown here: the bound of `simulate` for traced values
        # (the samples and jumps, each a step, plus 2**20), a loop bound, not a cost.
        extra = 0 if jumps is None else int(jumps.shape[0])
        steps = 4 * (int(ts.shape[0]) + extra) + 4096 + 2**20
        max_steps = 1 << (steps - 1).bit_length()
    controller = diffrax.ClipStepSizeController(
        diffrax.PIDController(rtol=simulator.rtol, atol=simulator.atol),
        step_ts=ts,
        jump_ts=jumps,
    )
    sol = diffrax.diffeqsolve(
        _LINEAR_TERM,
        simulator.solver,
        t0=ts[0],
        t1=ts[-1],
        dt0=None,
        y0=g0,
        args=(A, Bss, excitation, None if jumps is None else _guard(jumps, ts)),
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=controller,
        adjoint=diffrax.ForwardMode() if forward else diffrax.RecursiveCheckpointAdjoint(),
        max_steps=max_steps,
        throw=False,
    )
    return jnp.where(sol.result == diffrax.RESULTS.successful, sol.ys, jnp.nan)


def _channels(sensors: Sensors, G, u, MinvK, MinvC, D1):
    """The measured channels (m, p) from the states G (m, 2n) and forces u (m, r)."""
    n = MinvK.shape[0]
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
