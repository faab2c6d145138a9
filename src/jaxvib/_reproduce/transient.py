"""Transient-response identification (Eqs. 1-14), Tables 2 and 3.

Noise-free records from the exact zero-order-hold simulator (the paper's sampling and
differentiation are not given). Each structure is identified with the paper's excitation
types (harmonic, bang-bang, swept sine) with n forces in configuration space and with
one or a few forces in state space; then the 6th- and 4th-order models of the beam and
the membrane (Tables 2-3).
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .. import systems
from .._excitation import BangBang, Harmonic, SweptSine
from .._identify import ConfigurationSpace, StateSpace, identify
from .._model import StateSpaceModel, StructuralModel
from .._record import TimeRecord
from .._simulate import ZeroOrderHold, simulate
from .._solution import RESULTS
from ._report import Check, Report

FULL_ORDER_TOL = 1e-8  # noise-free full-order identification: the paper's "eight digits"
# Eigenvalues: the truss's near-triple 0.8485 cluster amplifies 1e-13 matrix errors to
# ~1e-8 in the eigenvalues, so frequencies are checked one digit looser than matrices.
EIG_TOL = 1e-7
RIGID_TOL = 1e-6  # rigid-body (Jordan-block) eigenvalues: ~sqrt of the matrix errors
REDUCED_TOL = 0.05  # 4th-order harmonic model: lower four frequencies within 5% of exact
DISTORTION = 5.0  # ... and bang-bang distorts them at least this many times more

# Tables 2 and 3 as printed (Exact, 6th order, 4th-order harmonic, 4th-order bang-bang);
# Table 3 rows in the paper's mode order (1,1), (2,1), (1,2), (2,2), (1,3), (2,3).
TABLE2 = [
    (5.6105, 5.6545, 5.6282, 11.2121),
    (35.1607, 35.1664, 35.2092, 36.0591),
    (98.451, 98.4524, 98.3340, 98.3429),
    (192.9246, 192.9292, 192.9283, 192.9373),
    (318.9182, 318.8330, None, None),
    (476.4086, 475.9983, None, None),
]
TABLE3 = [
    (21.0028, 21.0008, 20.4976, 21.2253),
    (41.9173, 41.9201, 42.0707, 41.9604),
    (21.1783, 21.0860, 21.4256, 31.0774),
    (42.0055, 41.9602, None, None),
    (21.4676, 21.4405, 21.4256, 34.5880),
    (42.1521, 42.1391, None, None),
]


@eqx.filter_jit
def _simulate(model, excitation, ts):
    return simulate(model, excitation, ts, simulator=ZeroOrderHold())


def _forced_at(model: StructuralModel, dofs) -> StructuralModel:
    B = np.eye(model.n)[:, list(dofs)]
    return StructuralModel(M=model.M, C=model.C, K=model.K, B=B, check=False)


def _frequencies(model) -> np.ndarray:
    """|lambda| of the eigenvalues with positive imaginary part (the undamped natural
    frequency for modal damping), ascending. `eigenvalues()` solves with M by LU, so an
    identified reduced model whose M is not positive definite still gives finite values."""
    n = model.state_space()[0].shape[0] // 2
    lam = np.asarray(model.eigenvalues())
    osc = lam[lam.imag > 1e-9 * max(np.abs(lam).max(), 1.0)]
    # Rigid-body modes: zero eigenvalues (a Jordan block), reported as 0.
    rigid = n - osc.size
    return np.sort(np.concatenate([np.zeros(max(rigid, 0)), np.abs(osc)]))


def _excitation(kind: str, r: int, wmax: float, duration: float, seed: int):
    rng = np.random.default_rng(seed)
    phases = rng.uniform(0, 2 * np.pi, r)
    if kind == "harmonic":
        omega = np.linspace(0.3, 1.2, r) * wmax if r > 1 else np.array([0.6 * wmax])
        return Harmonic(jnp.ones(r), omega, phases)
    if kind == "bang-bang":
        omega = np.linspace(0.2, 0.9, r) * wmax if r > 1 else np.array([0.4 * wmax])
        return BangBang(jnp.ones(r), omega, phases)
    return SweptSine(
        jnp.ones(r),
        rng.uniform(0.05, 0.3, r) * wmax,
        rng.uniform(1.1, 1.6, r) * wmax,
        duration,
        phases,
    )


def _matrix_errors(sol_model, truth: StructuralModel, space: str) -> dict[str, float]:
    def rel(a, b):
        return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(np.asarray(b)))

    if space == "configuration":
        return {k: rel(getattr(sol_model, k), getattr(truth, k)) for k in "MCK"}
    ref = StateSpaceModel.from_structural(truth)
    return {k: rel(getattr(sol_model, k), getattr(ref, k)) for k in ("MinvK", "MinvC", "D1")}


# (structure, space, forced DOFs (None: all), excitation, expected identifiable)
CASES = [
    ("spring-mass", "configuration", None, "harmonic", True),
    ("spring-mass", "configuration", None, "bang-bang", True),
    ("spring-mass", "configuration", None, "swept sine", True),
    ("spring-mass", "state", (7,), "harmonic", True),
    ("spring-mass", "state", (7,), "bang-bang", True),
    ("spring-mass", "state", (7,), "swept sine", True),
    ("plane truss", "configuration", None, "harmonic", False),
    ("plane truss", "configuration", None, "bang-bang", True),
    ("plane truss", "configuration", None, "swept sine", True),
    ("plane truss", "state", (0, 1, 2, 3, 4), "harmonic", False),
    ("plane truss", "state", (0, 1, 2, 3, 4), "bang-bang", True),
    ("plane truss", "state", (0, 1, 2, 3, 4), "swept sine", True),
    ("plane truss", "state", (0, 3, 7), "bang-bang", True),
    ("plane truss", "state", (1, 3, 5, 7), "bang-bang", False),
    ("cantilever beam", "configuration", None, "harmonic", True),
    ("cantilever beam", "configuration", None, "bang-bang", True),
    ("cantilever beam", "state", (5,), "harmonic", True),
    ("cantilever beam", "state", (5,), "swept sine", True),
    ("membrane", "configuration", None, "harmonic", True),
    ("membrane", "configuration", None, "bang-bang", True),
    ("membrane", "state", (0,), "swept sine", True),
]

STRUCTURES = {
    "spring-mass": (systems.spring_mass_chain, 200.0, 2001),
    "plane truss": (systems.plane_truss, 200.0, 2001),
    "cantilever beam": (systems.cantilever_beam, 4.0, 4001),
    "membrane": (systems.membrane, 20.0, 4001),
}


def _full_order(rep: Report) -> None:
    rep.lines.append(
        "Full-order models, noise-free (exact zero-order-hold records). Frequencies |lambda| "
        "(rad/s) of the identified and the true model's eigenvalues; errors are relative Frobenius errors of M, C, K (configuration space) or "
        "M^-1 K, M^-1 C, D1 (state space)."
    )
    for name, space, dofs, kind, expected in CASES:
        build, duration, m = STRUCTURES[name]
        truth = build()
        ts = jnp.linspace(0.0, duration, m)
        wmax = float(np.max(np.asarray(truth.natural_frequencies())))
        # Simulate with all n channels (silenced where not forced) to share one compile.
        forced = tuple(range(truth.n)) if dofs is None else dofs
        exc = _excitation(kind, truth.n, wmax, duration, seed=len(forced))
        mask = np.zeros(truth.n)
        mask[list(forced)] = 1.0
        exc = eqx.tree_at(lambda e: e.amplitudes, exc, exc.amplitudes * mask)
        rec = _simulate(truth, exc, ts)
        idx = np.asarray(forced)
        rec = TimeRecord(rec.t, rec.x, rec.v, rec.a, rec.f[:, idx], np.asarray(rec.B)[:, idx])
        model = _forced_at(truth, forced)
        ident = ConfigurationSpace() if space == "configuration" else StateSpace()
        sol = identify(rec, ident, throw=False)
        ok = bool(sol.result == RESULTS.successful)
        where = "all DOFs" if dofs is None else "DOFs " + ",".join(str(d + 1) for d in dofs)
        head = (
            f"{name}, {space} space, {kind}, {len(forced)} force(s) at {where}: "
            f"rank {int(sol.stats['rank'])}/{int(sol.stats['unknowns'])}, "
            f"cond {float(sol.stats['condition_number']):.3g}"
        )
        if not ok:
            rep.lines.append(f"  {head}: NOT identifiable (as expected: {not expected})")
            rep.add(Check(f"{head}: identifiable", float(ok), None, 0.0, "abs", float(expected)))
            continue
        errs = _matrix_errors(sol.model, model, space)
        # Damped |lambda| of the true model (the truss's damping is not proportional, so
        # these differ from its undamped Table 1 values).
        w_id, w_ex = _frequencies(sol.model), _frequencies(truth)
        rep.lines.append(f"  {head}: errors " + ", ".join(f"{k} {v:.1e}" for k, v in errs.items()))
        rep.lines.append("    identified " + " ".join(f"{w:.6f}" for w in w_id))
        rep.lines.append("    exact      " + " ".join(f"{w:.6f}" for w in w_ex))
        rep.add(Check(f"{head}: identifiable", float(ok), None, 0.0, "abs", float(expected)))
        for k, v in errs.items():
            rep.add(Check(f"{head}: {k} error", v, None, FULL_ORDER_TOL, "abs", 0.0))
        scale = max(float(w_ex.max()), 1.0)
        rigid = w_ex < 1e-9 * scale
        rep.add(
            Check(
                f"{head}: frequencies",
                float(np.max(np.abs(w_id - w_ex)[~rigid]) / scale),
                None,
                EIG_TOL,
                "abs",
                0.0,
            )
        )
        if rigid.any():
            # Rigid-body modes are 2x2 Jordan blocks at 0: a perturbation eps of the
            # matrices moves their eigenvalues by ~sqrt(eps), so 1e-14 errors in M, C, K
            # show as ~1e-8 here.
            rep.add(
                Check(
                    f"{head}: rigid-body eigenvalues",
                    float(np.max(w_id[rigid]) / scale),
                    None,
                    RIGID_TOL,
                    "abs",
                    0.0,
                )
            )


# Reduced-order models: 4 of the 6 DOFs measured and forced. Beam sensors at
# L/6, L/2, 5L/6, L; membrane DOFs 2, 4, 5, 6 (points (3a/4, b/6), (3a/4, b/2), (a/4, 5b/6),
# (3a/4, 5b/6)). Harmonic and bang-bang at the same four fundamental frequencies, below the
# lower four natural frequencies (half the midpoints between modes for the beam).
REDUCED = {
    "cantilever beam": ((0, 2, 4, 5), TABLE2),
    "membrane": ((1, 3, 4, 5), TABLE3),
}


def _drive(name, w):
    if name == "cantilever beam":
        return 0.25 * (w[:4] + w[1:5])
    return np.array([10.25, 10.65, 20.75, 21.25])


def _err4(f, w) -> float:
    return float(np.max(np.abs(f[:4] - w[:4]) / w[:4])) if f.size >= 4 else float("inf")


def _tables(rep: Report) -> None:
    for name, (dofs, table) in REDUCED.items():
        build, duration, m = STRUCTURES[name]
        truth = build()
        ts = jnp.linspace(0.0, duration, m)
        w = np.sort(np.asarray(truth.natural_frequencies()))
        phases = np.random.default_rng(0).uniform(0, 2 * np.pi, 4)
        drive = _drive(name, w)
        six = {}
        for kind, cls in (("harmonic", Harmonic), ("bang-bang", BangBang)):
            exc6 = cls(
                jnp.ones(6),
                np.concatenate([drive, drive[-1:] * [1.3, 1.6]]),
                np.concatenate([phases, [0.4, 2.2]]),
            )
            sol6 = identify(_simulate(truth, exc6, ts), ConfigurationSpace(), throw=False)
            six[kind] = _frequencies(sol6.model)
        red = {}
        for kind, cls in (("harmonic", Harmonic), ("bang-bang", BangBang)):
            rec = _simulate(_forced_at(truth, dofs), cls(jnp.ones(4), drive, phases), ts)
            sol = identify(rec.select(dofs), ConfigurationSpace(), throw=False)
            red[kind] = _frequencies(sol.model)
        label = "Table 2 (cantilever beam)" if name == "cantilever beam" else "Table 3 (membrane)"
        rep.lines.append("")
        rep.lines.append(
            f"{label}: natural frequencies (rad/s), paper's printed value / jaxvib "
            f"(4th order: DOFs {','.join(str(d + 1) for d in dofs)} measured and forced)"
        )
        rep.lines.append(
            f"{'exact':>9} | {'6th paper':>9} {'jaxvib':>10} | {'4th harm':>8} {'jaxvib':>8}"
            f" | {'4th bang':>8} {'jaxvib':>8}"
        )
        # jaxvib's numbers in ascending order beside the paper's rows sorted by exact value.
        rows = sorted(table, key=lambda row: row[0])
        for i, (ex, p6, p4h, p4b) in enumerate(rows):

            def cell(v, width=8):
                return f"{'-':>{width}}" if v is None else f"{v:{width}.4f}"

            h = red["harmonic"][i] if i < red["harmonic"].size and i < 4 else None
            b = red["bang-bang"][i] if i < red["bang-bang"].size and i < 4 else None
            rep.lines.append(
                f"{ex:9.4f} | {cell(p6, 9)} {six['harmonic'][i]:10.4f} | {cell(p4h)} {cell(h)}"
                f" | {cell(p4b)} {cell(b)}"
            )
        for kind in ("harmonic", "bang-bang"):
            err6 = float(np.max(np.abs(six[kind] - w) / w))
            rep.add(
                Check(
                    f"{label} 6th order ({kind}) vs exact", err6, None, FULL_ORDER_TOL, "abs", 0.0
                )
            )
        eh, eb = _err4(red["harmonic"], w), _err4(red["bang-bang"], w)
        rep.lines.append(
            f"4th order: max relative error of the lower four frequencies: harmonic {eh:.3f}, "
            f"bang-bang {eb:.3f} (bang-bang, rich in high harmonics, excites modes 5-6)"
        )
        rep.add(Check(f"{label} 4th order harmonic near exact", eh, None, REDUCED_TOL, "abs", 0.0))
        rep.add(
            Check(
                f"{label} 4th order bang-bang distorted more",
                DISTORTION * eh / eb,
                None,
                1.0,
                "abs",
                0.0,
            )
        )
    rep.lines.append(
        "The paper's 4th-order numbers depend on its sampling, differentiation and sensor "
        "positions (lost); the checks are qualitative: harmonic within "
        f"{REDUCED_TOL:.0%} of the exact lower modes, bang-bang at least {DISTORTION:g}x worse."
    )


def run() -> Report:
    rep = Report("Transient identification (Eqs. 1-14) and Tables 2-3")
    _full_order(rep)
    _tables(rep)
    return rep
