"""Test planning: is a model identifiable from forces at given locations with a given
waveform, and how well conditioned will the regression be?"""

from collections.abc import Sequence

import equinox as eqx
import numpy as np

from .._checks import UNSET, renamed
from .._excitation import AbstractExcitation
from .._model import StructuralModel
from .._simulate import AbstractSimulator, Diffrax, ZeroOrderHold, simulate
from .._solution import RESULTS
from .base import AbstractIdentifier, identify
from .configuration_space import ConfigurationSpace


class Identifiability(eqx.Module):
    """The answer of [`jaxvib.identifiability`][].

    **Fields:**

    - `verdict`: `"identifiable"`, `"ill-conditioned"` (full rank but the condition number
      exceeds `max_condition`: noise will be amplified) or `"not identifiable"`.
    - `identifiable`: True unless the verdict is `"not identifiable"`.
    - `rank`, `unknowns`: numerical rank and number of columns of the regressor.
    - `condition_number`: of the column-scaled regressor (what multiplies relative noise).
    - `controllable`: whether (A, B) passes the PBH controllability test (necessary, not
      sufficient: the waveforms must also be rich enough).
    - `uncontrollable_eigenvalues`: eigenvalues of A that the force locations cannot excite.
    - `explanation`: why, and what to change.
    """

    verdict: str
    identifiable: bool
    rank: int
    unknowns: int
    condition_number: float
    controllable: bool
    uncontrollable_eigenvalues: np.ndarray
    explanation: str


@eqx.filter_jit
def _simulate_zoh(model, excitation, ts, simulator):
    # Compiled once per shape and excitation type, so planning many placements is cheap.
    return simulate(model, excitation, ts, simulator=simulator)


def _uncontrollable(model: StructuralModel, tol: float = 1e-7) -> np.ndarray:
    # Popov-Belevitch-Hautus: (A, B) is controllable iff [A - lambda I, B] has full row rank
    # at every eigenvalue lambda of A. Evaluated at the computed eigenvalues (a Jordan block
    # such as a rigid-body mode perturbs them by ~sqrt(eps), hence the loose tolerance).
    A, Bs = (np.asarray(z) for z in model.state_space())
    N = A.shape[0]
    scale = max(np.linalg.norm(A, 2), np.linalg.norm(Bs, 2), 1e-300)
    bad = []
    for lam in np.linalg.eigvals(A):
        s = np.linalg.svd(np.hstack([A - lam * np.eye(N), Bs]) / scale, compute_uv=False)
        if s[-1] <= tol:
            bad.append(lam)
    return np.asarray(bad, dtype=complex)


def _fmt(lams, scale: float) -> str:
    out = []
    for lam in lams:
        re = 0.0 if abs(lam.real) < 1e-6 * scale else lam.real
        im = 0.0 if abs(lam.imag) < 1e-6 * scale else lam.imag
        if im < 0:
            continue
        s = f"{re:.4g}" if im == 0 else f"{re:.4g} +- {im:.4g}j"
        if s not in out:
            out.append(s)
    return ", ".join(out)


def identifiability(
    model: StructuralModel,
    excitation,
    ts,
    identifier: AbstractIdentifier | None = None,
    *,
    B=None,
    simulator: AbstractSimulator | None = UNSET,
    max_condition: float = 1e8,
    method: AbstractSimulator | None = UNSET,
) -> Identifiability:
    r"""Plan a test: can `identifier` recover `model` from forces at `B` with this waveform?

    Simulates the noise-free response (Eq. 1), builds the regressor of Eq. (3) or Eq. (14)
    and reports its rank and condition number, together with the controllability of
    (A, B) of Eqs. (10)-(12). Controllability is necessary (an uncontrollable mode never
    shows in the response) but not sufficient: the waveforms must also be rich enough. On
    the free-free truss, for instance, single-frequency sines leave the state-space
    regressor rank deficient for any number of forces, because the rigid-body motion
    (the double integral of a sine: a ramp, a constant and the sine itself) follows the
    inputs; bang-bang, swept-sine or multisine forcing works.

    **Arguments:**

    - `model`: the (a-priori) [`jaxvib.StructuralModel`][] of the structure.
    - `excitation`: the planned excitation with `r` channels, or a sequence of them
      (several tests stacked in one regression).
    - `ts`: (m,) sample times of each test.
    - `identifier`: default `ConfigurationSpace()`.
    - `B`: (n, r) force locations to try instead of `model.B`.
    - `simulator` (deprecated spelling `method=`): default `ZeroOrderHold()` on a uniform grid (fast, and exact for
      the held input), else `Diffrax()`.
    - `max_condition`: condition numbers above this count as `"ill-conditioned"`.

    **Returns:** an [`jaxvib.Identifiability`][].

    **Example:**

    ```python
    truss = jaxvib.systems.plane_truss()
    plan = jaxvib.identifiability(truss, jaxvib.BangBang(jnp.ones(5), ...), ts,
                                  jaxvib.StateSpace(), B=jnp.eye(8)[:, :5])
    plan.verdict, plan.condition_number
    ```
    """
    if not isinstance(model, StructuralModel):
        raise TypeError(f"`model` must be a StructuralModel, got {type(model).__name__}.")
    identifier = ConfigurationSpace() if identifier is None else identifier
    if not isinstance(identifier, AbstractIdentifier):
        raise TypeError(
            f"`identifier` must be a jaxvib identifier, got {type(identifier).__name__}."
        )
    if B is not None:
        model = StructuralModel(M=model.M, C=model.C, K=model.K, B=B, check=False)
    excitations = (
        list(excitation)
        if isinstance(excitation, Sequence) and not isinstance(excitation, AbstractExcitation)
        else [excitation]
    )
    method = renamed(
        simulator, method, new="simulator", old="method", where="identifiability", default=None
    )
    if method is None:
        d = np.diff(np.asarray(ts, dtype=float))
        method = ZeroOrderHold() if d.size and np.allclose(d, d[0], rtol=1e-9) else Diffrax()
    sim = _simulate_zoh if isinstance(method, ZeroOrderHold) else simulate
    records = [sim(model, e, ts, simulator=method) for e in excitations]
    data = records[0] if len(records) == 1 else records
    sol = identify(data, identifier, throw=False)
    st = {k: np.asarray(v) for k, v in sol.stats.items()}
    rank, unknowns = int(st["rank"]), int(st["unknowns"])
    cond = float(st["condition_number"])
    ok = bool(np.all(np.asarray(sol.result == RESULTS.successful)))
    bad = _uncontrollable(model)
    scale = float(np.max(np.abs(np.linalg.eigvals(np.asarray(model.state_space()[0])))))
    controllable = bad.size == 0
    lines = []
    if ok:
        verdict = "identifiable" if cond <= max_condition else "ill-conditioned"
        lines.append(
            f"{type(identifier).__name__}: the regressor has full rank {rank} = {unknowns} "
            f"unknowns, condition number {cond:.3g}."
        )
        if verdict == "ill-conditioned":
            lines.append(
                f"The condition number exceeds {max_condition:.1g}: measurement noise will be "
                "amplified accordingly; use richer or larger excitations or more force "
                "locations."
            )
    else:
        verdict = "not identifiable"
        lines.append(identifier.explain(data, sol))
    if not controllable:
        lines.append(
            f"(A, B) is not controllable: the eigenvalues {_fmt(bad, scale)} (rigid-body modes have 0) cannot be excited from "
            "these force locations (PBH test), so no waveform can make them identifiable; "
            "move or add forces."
        )
    elif not ok:
        lines.append(
            "(A, B) is controllable, so the force locations can excite every mode: the "
            "waveforms are not rich enough."
        )
        n_rigid = int(np.sum(np.asarray(model.natural_frequencies()) < 1e-6))
        if n_rigid and any(type(e).__name__ == "Harmonic" for e in excitations):
            lines.append(
                f"The structure has {n_rigid} rigid-body modes: under a single-frequency "
                "sine their displacement is a ramp, a constant and the input sine itself, "
                "so it is a combination of the force and other columns. Use bang-bang, "
                "swept-sine or multisine forcing."
            )
    return Identifiability(
        verdict=verdict,
        identifiable=verdict != "not identifiable",
        rank=rank,
        unknowns=unknowns,
        condition_number=cond,
        controllable=controllable,
        uncontrollable_eigenvalues=bad,
        explanation=" ".join(lines),
    )
