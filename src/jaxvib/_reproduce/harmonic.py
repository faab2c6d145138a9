"""Identification using nonresonant harmonic excitations (Eqs. 22-32) and its numerical
results: the truss with thirty frequencies, frequency bands below / inside / above the
natural frequencies, and the minimum number of excitations in state space."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np

from .. import systems
from .._harmonic import harmonic_forces
from .._identify import ConfigurationSpace, StateSpace, identify
from .._model import StateSpaceModel, StructuralModel
from .._simulate import steady_state
from .._solution import RESULTS
from ._report import Check, Report

K = 30
EIGHT_DIGITS = 1e-8
PAPER_OMEGA = 0.60 + 0.01 * np.arange(K)
# "Below" for the free-free truss means below its lowest flexible frequency (0.4592): its
# three rigid-body modes sit at 0, and every positive frequency is above them.
BANDS = {
    "spring-mass": {
        "below": np.linspace(0.02, 0.10, K),
        "inside": np.linspace(0.12, 1.17, K),
        "above": np.linspace(1.20, 2.00, K),
    },
    "plane truss": {
        "below": np.linspace(0.05, 0.45, K),
        "inside": PAPER_OMEGA,
        "above": np.linspace(1.12, 2.00, K),
    },
}
BUILDERS = {"spring-mass": systems.spring_mass_chain, "plane truss": systems.plane_truss}
PAPER_MINIMUM = {"spring-mass": 3, "plane truss": 4}


def _rel(a, b):
    return jnp.linalg.norm(a - b) / jnp.linalg.norm(b)


def _errors(model, record):
    cs = identify(record, ConfigurationSpace(), throw=False)
    ss = identify(record, StateSpace(), throw=False)
    ref = StateSpaceModel.from_structural(model)
    e_cs = {q: float(_rel(getattr(cs.model, q), getattr(model, q))) for q in ("M", "C", "K")}
    e_ss = {q: float(_rel(getattr(ss.model, q), getattr(ref, q))) for q in ("MinvK", "MinvC", "D1")}
    return cs, ss, e_cs, e_ss


def _max_geometric_multiplicity(model) -> int:
    """Fewest inputs that can make (A, B) controllable: the largest number of independent
    eigenvectors of A for one eigenvalue (an independent check, from the model alone)."""
    A = np.asarray(model.state_space()[0])
    lam = np.linalg.eigvals(A)
    scale = np.linalg.norm(A)
    best = 1
    for val in lam:
        s = np.linalg.svd(A - val * np.eye(A.shape[0]), compute_uv=False)
        best = max(best, int(np.sum(s <= 1e-7 * scale)))
    return best


def _placement_study(r: int):
    """State-space identification for every placement of r force channels on the 8 DOFs,
    one compiled, vmapped call per r (M, C, K and the band are arguments)."""
    combos = np.array(list(itertools.combinations(range(8), r)))
    Bs = jnp.asarray(np.eye(8)[:, combos].transpose(1, 0, 2))
    S, C = harmonic_forces(K, r)

    @jax.jit
    def run(M, Cd, Kd, omega):
        def one(B):
            model = StructuralModel(M=M, C=Cd, K=Kd, B=B, check=False)
            sol = identify(steady_state(model, omega, S, C), StateSpace(), throw=False)
            ref = StateSpaceModel.from_structural(model)
            err = jnp.max(
                jnp.stack(
                    [_rel(getattr(sol.model, q), getattr(ref, q)) for q in ("MinvK", "MinvC", "D1")]
                )
            )
            return sol.result == RESULTS.successful, sol.stats["condition_number"], err

        return jax.vmap(one)(Bs)

    return combos, run


def run() -> Report:
    rep = Report("Nonresonant harmonic steady-state identification (Eqs. 22-32)")
    L = rep.lines
    truss = systems.plane_truss()

    # 1. The paper's truss with thirty frequencies 0.60 ... 0.89 rad/s.
    L.append(
        "Plane truss, 30 frequencies 0.60-0.89 rad/s, 8 force channels with phases varied "
        "nonlinearly (jaxvib.harmonic_forces); relative errors (paper: 'identified exactly'):"
    )
    S, C = harmonic_forces(K, 8)
    for kind, q in (("displacement", "x"), ("acceleration", "a")):
        rec = steady_state(truss, PAPER_OMEGA, S, C, quantity=q)
        cs, ss, e_cs, e_ss = _errors(truss, rec)
        L.append(
            f"  {kind:<12}  M {e_cs['M']:.1e}  C {e_cs['C']:.1e}  K {e_cs['K']:.1e}  "
            f"(cond {float(cs.stats['condition_number']):.2e})   M^-1K {e_ss['MinvK']:.1e}  "
            f"M^-1C {e_ss['MinvC']:.1e}  D1 {e_ss['D1']:.1e}  "
            f"(cond {float(ss.stats['condition_number']):.2e})"
        )
        for name, err in {**e_cs, **e_ss}.items():
            rep.add(Check(f"truss 0.60-0.89 {kind} {name}", err, None, EIGHT_DIGITS, "abs", 0.0))

    # 2. Bands below, inside and above the natural frequencies (displacement amplitudes).
    L.append("")
    L.append("Frequency bands (30 frequencies each, 8 channels), max relative error / cond:")
    L.append(
        f"  {'structure':<12} {'band':<7} {'rad/s':<12} {'config. space':>22} {'state space':>22}"
    )
    for sname, bands in BANDS.items():
        model = BUILDERS[sname]()
        for bname, omega in bands.items():
            rec = steady_state(model, omega, S, C)
            cs, ss, e_cs, e_ss = _errors(model, rec)
            ecs, ess = max(e_cs.values()), max(e_ss.values())
            L.append(
                f"  {sname:<12} {bname:<7} {omega[0]:.2f}-{omega[-1]:.2f}   "
                f"{ecs:9.1e} / {float(cs.stats['condition_number']):8.1e}   "
                f"{ess:9.1e} / {float(ss.stats['condition_number']):8.1e}"
            )
            rep.add(
                Check(f"{sname} {bname} configuration space", ecs, None, EIGHT_DIGITS, "abs", 0.0)
            )
            rep.add(Check(f"{sname} {bname} state space", ess, None, EIGHT_DIGITS, "abs", 0.0))

    # 3. Minimum number of excitations (force channels r) in state space.
    L.append("")
    L.append(
        "Minimum number of excitations in state space. 'Excitations' are force channels r: "
        "K frequencies give 2K rows for 2n + r unknowns, so no count of frequencies as small "
        "as 3 or 4 can work (K >= (2n + r)/2, i.e. 9-12 here); the paper's three and four "
        "are channel counts, as in its transient section. For r = 1..8, channels on DOFs "
        "1..r (the paper's likely order) and on the best of all C(8, r) placements; "
        "'ok' = identified to eight digits."
    )
    studies = {r: _placement_study(r) for r in range(1, 9)}
    for sname, bands in BANDS.items():
        model = BUILDERS[sname]()
        g = _max_geometric_multiplicity(model)
        for bname, omega in bands.items():
            first_ok, any_ok = None, None
            cells = []
            for r in range(1, 9):
                combos, fn = studies[r]
                ok, cond, err = (
                    np.asarray(q) for q in fn(model.M, model.C, model.K, jnp.asarray(omega))
                )
                good = ok & (err <= EIGHT_DIGITS)
                if good[0] and first_ok is None:
                    first_ok = r
                if good.any() and any_ok is None:
                    any_ok = r
                best = int(np.argmin(np.where(good, cond, np.inf))) if good.any() else 0
                cells.append(
                    f"r={r}: 1..r {'ok' if good[0] else '--'} {cond[0]:.0e}; "
                    f"{int(good.sum())}/{len(good)} ok, best {cond[best]:.0e}"
                )
            L.append(
                f"  {sname} {bname}: DOFs 1..r need r = {first_ok}, best placement r = {any_ok} "
                f"(paper {PAPER_MINIMUM[sname]}; controllability bound {g})"
            )
            L.extend(f"      {c}" for c in cells)
            if bname == "inside":
                # The rank criterion meets the controllability bound in the band of the modes.
                rep.add(
                    Check(
                        f"{sname} inside: fewest channels",
                        float(any_ok),
                        None,
                        0.0,
                        "abs",
                        float(g),
                    )
                )
            if sname == "plane truss":
                rep.add(
                    Check(
                        f"plane truss {bname}: channels on DOFs 1..r",
                        float(first_ok),
                        float(PAPER_MINIMUM[sname]),
                        0.0,
                    )
                )
    L.append(
        "  The truss needs 3 channels in principle (three rigid-body modes, eigenvalue 0 with "
        "three eigenvectors) but 4 in DOF order: u1, v1, u2 exert no moment about node 1, so "
        "the rigid rotation is not excited. The chain is controllable from one force; its "
        "condition number falls by about 10x per added channel in DOF order, and three "
        "channels are the fewest that keep it below ~1e6 inside the band: a plausible reading "
        "of the paper's three, whose arithmetic precision is not given."
    )
    return rep
