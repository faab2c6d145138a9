"""The paper's structures: Table 1 (all 30 printed values), the matrices of Figs. 1-4 and
Examples 1-2, and the builders' argument checks."""

import numpy as np
import pytest
import scipy.integrate as si

import jaxvib as jv
from jaxvib.systems import _beam

# Table 1 as printed (rad/s). Membrane in the paper's order: modes (1,1), (2,1), (1,2),
# (2,2), (1,3), (2,3).
TABLE1 = {
    "spring_mass_chain": [0.1107, 0.3284, 0.5349, 0.7232, 0.8868, 1.0203, 1.1190, 1.1796],
    "plane_truss": [0.0, 0.0, 0.0, 0.4592, 0.8485, 0.8485, 0.8485, 1.1086],
    "cantilever_beam": [5.6105, 35.1607, 98.4510, 192.9246, 318.9182, 476.4086],
    "membrane": [21.0028, 41.9173, 21.1783, 42.0055, 21.4676, 42.1521],
}
LAST_DIGIT = 1e-4  # one unit of the last printed digit


def test_table1_has_all_printed_values():
    # 8 + 8 + 6 + 6 numbers (the beam and membrane columns end in dashes).
    assert sum(len(v) for v in TABLE1.values()) == 28


@pytest.mark.parametrize("name", ["spring_mass_chain", "plane_truss", "cantilever_beam"])
def test_table1_natural_frequencies(name):
    w = np.asarray(getattr(jv.systems, name)().natural_frequencies())
    np.testing.assert_allclose(w, TABLE1[name], rtol=0, atol=LAST_DIGIT)


def test_table1_membrane_in_the_papers_order():
    np.testing.assert_allclose(
        jv.systems.membrane_frequencies(), TABLE1["membrane"], rtol=0, atol=LAST_DIGIT
    )
    # The modal model has those six frequencies as its own eigenvalues.
    w = np.asarray(jv.systems.membrane().natural_frequencies())
    np.testing.assert_allclose(w, np.sort(jv.systems.membrane_frequencies()), rtol=1e-10)
    np.testing.assert_allclose(w, np.sort(TABLE1["membrane"]), rtol=0, atol=LAST_DIGIT)


def test_reproduce_table1_section_passes():
    from jaxvib._reproduce import table1

    report = table1.run()
    assert report.ok and len(report.checks) >= 30


def test_cantilever_eigenvalues_solve_the_frequency_equation():
    w = jv.systems.cantilever_eigenvalues(8)
    beta = np.sqrt(w / np.sqrt(495.0 / (2.4 * 3.0**4)))
    # cos(b) cosh(b) = -1, written as cos(b) + 1/cosh(b) = 0 (cosh(20) ~ 2e8).
    np.testing.assert_allclose(np.cos(beta) + 1 / np.cosh(beta), 0.0, atol=1e-12)
    np.testing.assert_allclose(beta[:2], [1.8751040687, 4.6940911330], rtol=1e-10)


def test_chain_matrices_of_fig1():
    model = jv.systems.spring_mass_chain()
    D = 2 * np.eye(8) - np.eye(8, k=1) - np.eye(8, k=-1)
    D[-1, -1] = 1
    np.testing.assert_array_equal(model.M, 100 * np.eye(8))
    np.testing.assert_array_equal(model.K, 36 * D)
    np.testing.assert_array_equal(model.C, 45 * D)
    np.testing.assert_array_equal(model.B, np.eye(8))


def test_chain_with_unequal_dashpots_is_non_proportional():
    model = jv.systems.spring_mass_chain(
        n=4, m=[1.0, 2, 3, 4], k=[5.0, 6, 7, 8], c=[1.0, 0, 2, 0.5]
    )
    M, C, K = (np.asarray(getattr(model, q)) for q in "MCK")
    np.testing.assert_array_equal(np.diag(M), [1, 2, 3, 4])
    assert K[0, 0] == 5 + 6 and K[0, 1] == -6 and K[3, 3] == 8
    assert C[1, 1] == 0 + 2 and C[2, 3] == -0.5
    assert np.linalg.norm(C @ np.linalg.solve(M, K) - K @ np.linalg.solve(M, C)) > 1e-3


def test_truss_of_fig2():
    model = jv.systems.plane_truss()
    M, C, K = (np.asarray(getattr(model, q)) for q in "MCK")
    np.testing.assert_array_equal(M, 100 * np.eye(8))
    # Three rigid-body modes: x and y translation and the rotation about the centre.
    xy = np.array([[0.0, 0], [1, 0], [1, 1], [0, 1]]) - 0.5
    rigid = np.stack(
        [np.tile([1.0, 0], 4), np.tile([0.0, 1], 4), np.stack([-xy[:, 1], xy[:, 0]], 1).ravel()],
        axis=1,
    )
    np.testing.assert_allclose(K @ rigid, 0, atol=1e-12)
    np.testing.assert_allclose(C @ rigid, 0, atol=1e-12)  # rigid-body modes undamped
    assert np.linalg.matrix_rank(K) == 5
    # Bar 1-2 (along x, k = 36) couples u1 and u2 only.
    assert K[0, 2] == -36 and K[1, 3] == 0
    # Documented damping: symmetric, positive semi-definite, not proportional.
    np.testing.assert_allclose(C, C.T)
    assert np.min(np.linalg.eigvalsh(C)) > -1e-12
    assert np.linalg.norm(C @ np.linalg.solve(M, K) - K @ np.linalg.solve(M, C)) > 1e-2


def test_beam_eigenfunctions_are_mass_orthonormal_and_clamped():
    beta = _beam._beta_roots(6)
    s = np.linspace(0.0, 3.0, 4001)
    phi = _beam._shapes(beta, s, 2.4, 3.0)
    gram = 2.4 * si.simpson(phi[:, :, None] * phi[:, None, :], x=s, axis=0)
    np.testing.assert_allclose(gram, np.eye(6), atol=1e-8)
    np.testing.assert_allclose(phi[0], 0, atol=1e-12)  # clamped: phi(0) = 0
    np.testing.assert_allclose((phi[1] - phi[0]) / (s[1] - s[0]), 0, atol=1e-2)
    # The textbook form (fine for the first modes, before cosh overflows the digits).
    b, xi = beta[None, :3], (s / 3.0)[:, None]
    sigma = (np.cosh(b) + np.cos(b)) / (np.sinh(b) + np.sin(b))
    text = np.cosh(b * xi) - np.cos(b * xi) - sigma * (np.sinh(b * xi) - np.sin(b * xi))
    np.testing.assert_allclose(phi[:, :3], text / np.sqrt(2.4 * 3.0), atol=1e-9)


def test_beam_modal_model():
    model = jv.systems.cantilever_beam(zeta=[0.01, 0.02, 0.03, 0.04, 0.05, 0.06])
    zeta = np.asarray(model.damping_ratios())
    np.testing.assert_allclose(zeta[0::2], [0.01, 0.02, 0.03, 0.04, 0.05, 0.06], rtol=1e-8)
    np.testing.assert_allclose(model.B, np.eye(6), atol=1e-10)  # actuators at the sensors
    # Mode shapes at the sensors are the eigenfunctions there (up to sign).
    _, E = model.modes()
    phi = _beam._shapes(_beam._beta_roots(6), 3.0 * np.arange(1, 7) / 6, 2.4, 3.0)
    np.testing.assert_allclose(np.abs(np.asarray(E)), np.abs(phi), rtol=1e-7, atol=1e-9)
    # Fewer modes, one actuator at the tip.
    four = jv.systems.cantilever_beam(4, actuators=[3.0])
    assert four.n == 4 and four.r == 1
    np.testing.assert_allclose(four.natural_frequencies(), TABLE1["cantilever_beam"][:4], atol=1e-4)


def test_membrane_modal_model():
    model = jv.systems.membrane(zeta=0.02, actuators=[(0.05, 0.5), (0.1, 1.3)])
    assert model.r == 2
    np.testing.assert_allclose(np.asarray(model.damping_ratios()), 0.02, rtol=1e-8)


def test_examples_1_and_2():
    e1, prior = jv.systems.example1(), jv.systems.example1_prior()
    np.testing.assert_array_equal(e1.M, np.diag([100.0, 200.0]))
    np.testing.assert_array_equal(e1.K, [[72.0, -36.0], [-36.0, 72.0]])
    np.testing.assert_array_equal(e1.C, np.zeros((2, 2)))
    np.testing.assert_array_equal(prior.M, np.diag([90.0, 220.0]))
    np.testing.assert_array_equal(prior.K, [[65.0, -32.0], [-32.0, 79.0]])
    # Example 2: the printed eigenvalues, to within a few units of their sixth decimal.
    lam = np.asarray(jv.systems.example2().eigenvalues())
    printed = np.array(
        [-0.027406 - 0.545796j, -0.027406 + 0.545796j, -0.222593 - 2.578255j, -0.222593 + 2.578255j]
    )
    np.testing.assert_allclose(lam.real, printed.real, atol=4e-6)
    np.testing.assert_allclose(lam.imag, printed.imag, atol=4e-6)


BAD_BUILDERS = [
    (jv.systems.spring_mass_chain, dict(n=0), "`n` must be a positive integer"),
    (jv.systems.spring_mass_chain, dict(n=2.5), "`n` must be a positive integer"),
    (jv.systems.spring_mass_chain, dict(m=-1.0), "`m` must be positive"),
    (jv.systems.spring_mass_chain, dict(k=np.nan), "`k` must be finite"),
    (jv.systems.spring_mass_chain, dict(c=-1.0), "`c` must be non-negative"),
    (
        jv.systems.spring_mass_chain,
        dict(m=[1.0, 2.0]),
        r"`m` must be a scalar or have shape \(8,\)",
    ),
    (jv.systems.spring_mass_chain, dict(B=np.ones((3, 1))), "`B` must be n x r"),
    (jv.systems.plane_truss, dict(m=0.0), "`m` must be positive"),
    (jv.systems.plane_truss, dict(k=[1.0, 2.0]), r"`k` must be a scalar or have shape \(5,\)"),
    (jv.systems.plane_truss, dict(dashpots=-2.0), "`dashpots` must be non-negative"),
    (jv.systems.plane_truss, dict(m=[1.0] * 7 + [np.nan]), "`m` must be finite"),
    (jv.systems.cantilever_beam, dict(n_modes=0), "`n_modes` must be a positive integer"),
    (jv.systems.cantilever_beam, dict(EI=-1.0), "`EI` must be positive"),
    (jv.systems.cantilever_beam, dict(sensors=[1.0, 2.0]), "`sensors` must hold 6 positions"),
    (
        jv.systems.cantilever_beam,
        dict(sensors=[0.5, 1, 1.5, 2, 2.5, 3.5]),
        r"`sensors` must lie in \(0, 3.0\]",
    ),
    (jv.systems.cantilever_beam, dict(actuators=[[1.0]]), "`actuators` must be a 1-D list"),
    (jv.systems.cantilever_beam, dict(sensors=[1.0] * 6), "do not observe every mode"),
    (jv.systems.cantilever_beam, dict(zeta=-0.1), "`zeta` must be non-negative"),
    (jv.systems.membrane, dict(modes=[(1, 0)]), "`modes` must be a list of positive integer"),
    (jv.systems.membrane, dict(modes=[(1, 1), (2, 1)]), "`sensors` must be given"),
    (jv.systems.membrane, dict(sensors=[(0.1, 0.1)] * 5), "`sensors` must hold 6 points"),
    (jv.systems.membrane, dict(sensors=[(0.2, 0.1)] * 6), "strictly inside"),
    (jv.systems.membrane, dict(sensors=[(0.075, 1.0)] * 6), "do not observe every mode"),
    (jv.systems.membrane, dict(actuators=[0.1, 0.2]), r"`actuators` must be a list of \(x, y\)"),
    (jv.systems.membrane, dict(a=0.0), "`a` must be positive"),
    (jv.systems.membrane, dict(zeta=[0.01, 0.02]), r"`zeta` must be a scalar or have shape \(6,\)"),
]


@pytest.mark.parametrize("builder, kwargs, msg", BAD_BUILDERS)
def test_builders_reject_bad_arguments(builder, kwargs, msg):
    with pytest.raises(ValueError, match=msg):
        builder(**kwargs)


def test_every_builder_is_covered_by_the_bad_argument_table():
    covered = {b.__name__ for b, _, _ in BAD_BUILDERS}
    builders = {"spring_mass_chain", "plane_truss", "cantilever_beam", "membrane"}
    assert builders <= covered
