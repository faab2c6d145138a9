"""StateSpace (Eqs. 13-14): one force for the chain and the beam; which force numbers and
placements identify the free-free truss."""

import itertools

import numpy as np
import pytest

import jaxvib as jv
from helpers import (
    EIGHT_DIGITS,
    GRIDS,
    STRUCTURES,
    drive_only,
    rich_excitations,
    state_space_errors,
    with_forces,
)
from jaxvib._identify._identifiability import _uncontrollable


@pytest.mark.parametrize(("name", "dof"), [("spring_mass_chain", 7), ("cantilever_beam", 5)])
def test_single_force_recovers_state_space(name, dof):
    # One force, at the free end (chain mass 8, beam tip), with a 12-tone multisine from
    # 0.05 to 1.3 times the highest natural frequency: rich enough to excite every mode.
    model = STRUCTURES[name]()
    rec = drive_only(model, rich_excitations(model, "multisine"), GRIDS[name], [dof])
    assert rec.f.shape[1] == 1
    sol = jv.identify(rec, jv.StateSpace())
    errs = state_space_errors(sol.model, with_forces(model, [dof]))
    assert max(errs.values()) <= EIGHT_DIGITS, errs
    lam, ref = np.asarray(sol.model.eigenvalues()), np.asarray(model.eigenvalues())
    assert np.max(np.abs(lam - ref)) <= 1e-8 * np.max(np.abs(ref))


@pytest.mark.parametrize("name", ["spring_mass_chain", "plane_truss"])
def test_n_forces_recovers_state_space(name):
    model = STRUCTURES[name]()
    rec = drive_only(model, rich_excitations(model, "multisine"), GRIDS[name], range(model.n))
    sol = jv.identify(rec, jv.StateSpace())
    assert max(state_space_errors(sol.model, model).values()) <= EIGHT_DIGITS


def _controllable_placements(r):
    truss = STRUCTURES["plane_truss"]()
    good = [
        d
        for d in itertools.combinations(range(8), r)
        if _uncontrollable(with_forces(truss, d)).size == 0
    ]
    return good, len(list(itertools.combinations(range(8), r)))


def test_truss_placements_by_controllability():
    # A zero eigenvalue of geometric multiplicity 3 (the rigid-body modes) needs >= 3
    # forces whose rigid-body resultants (Fx, Fy, moment) are independent. Four forces fail
    # when their lines of action are all parallel or all meet at one node; five never can
    # (at most two horizontal forces share a line, and two vertical ones), so any five
    # placements work: the paper's "minimum of five excitations".
    counts = {r: _controllable_placements(r) for r in (2, 3, 4, 5)}
    assert len(counts[2][0]) == 0
    assert (len(counts[3][0]), counts[3][1]) == (32, 56)
    assert (len(counts[4][0]), counts[4][1]) == (64, 70)
    assert (len(counts[5][0]), counts[5][1]) == (56, 56)
    bad4 = set(itertools.combinations(range(8), 4)) - set(counts[4][0])
    assert (0, 1, 2, 7) in bad4  # u1, v1, u2, v4: every line through node 1
    assert (1, 3, 5, 7) in bad4  # all vertical


TRUSS_CASES = [
    ((0, 3, 7), True),  # three independent rigid-body resultants suffice for bang-bang
    ((0, 1, 2), False),  # u1, v1, u2: all through node 1
    ((0, 1, 2, 7), False),  # four forces through node 1
    ((0, 1, 3, 6), True),
    ((0, 1, 2, 3, 4), True),  # five: any placement
    ((1, 3, 5, 6, 7), True),
    ((0, 2, 4, 6, 7), True),
]


def test_truss_force_numbers_and_placements():
    truss = STRUCTURES["plane_truss"]()
    exc = rich_excitations(truss, "bang_bang", seed=3)
    for dofs, works in TRUSS_CASES:
        rec = drive_only(truss, exc, GRIDS["plane_truss"], dofs)
        sol = jv.identify(rec, jv.StateSpace(), throw=False)
        ok = sol.result == jv.RESULTS.successful
        assert bool(ok) == works, dofs
        if works:
            errs = state_space_errors(sol.model, with_forces(truss, dofs))
            assert max(errs.values()) <= EIGHT_DIGITS, (dofs, errs)


def test_truss_harmonic_is_rank_deficient_for_any_number_of_forces():
    # Single-frequency sines from rest: the rigid-body displacement is a ramp, a constant
    # and the input sine; one combination of the three rigid-body coordinates cancels the
    # ramp and the constant and lies in the span of the force columns. Rank = unknowns - 1.
    truss = STRUCTURES["plane_truss"]()
    exc = rich_excitations(truss, "harmonic")
    for dofs in ((0, 1, 2, 3, 4), tuple(range(8))):
        rec = drive_only(truss, exc, GRIDS["plane_truss"], dofs)
        sol = jv.identify(rec, jv.StateSpace(), throw=False)
        assert sol.result == jv.RESULTS.rank_deficient
        assert int(sol.stats["rank"]) == int(sol.stats["unknowns"]) - 1


def test_record_without_forces_has_empty_input_matrix():
    # No force channels: the regressor is [x, v] and D1 is empty (shapes only: this record
    # was forced, so the estimate itself is meaningless).
    model = STRUCTURES["spring_mass_chain"]()
    rec = drive_only(
        model, rich_excitations(model, "multisine"), GRIDS["spring_mass_chain"], range(8)
    )
    free = jv.TimeRecord(rec.t, rec.x, rec.v, rec.a)
    sol = jv.identify(free, jv.StateSpace(), throw=False)
    assert sol.model.D1.shape == (8, 0)
    assert int(sol.stats["unknowns"]) == 16
