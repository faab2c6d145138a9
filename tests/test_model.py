"""StructuralModel and StateSpaceModel against scipy's eigensolvers and the definitions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

import jaxvib as jv


def random_model(n=5, r=3, seed=0):
    """Random SPD M, K and a symmetric non-proportional C, with an n x r B."""
    rng = np.random.default_rng(seed)
    G = rng.normal(size=(n, n))
    M = G @ G.T + n * np.eye(n)
    H = rng.normal(size=(n, n))
    K = H @ H.T + np.eye(n)
    D = rng.normal(size=(n, n))
    C = 0.05 * (D @ D.T)
    return M, C, K, rng.normal(size=(n, r))


def test_natural_frequencies_match_scipy_generalised_eigenproblem():
    M, C, K, B = random_model()
    model = jv.StructuralModel(M=M, C=C, K=K, B=B)
    w = np.asarray(model.natural_frequencies())
    np.testing.assert_allclose(w, np.sqrt(sl.eigh(K, M, eigvals_only=True)), rtol=1e-12)
    assert np.all(np.diff(w) >= 0)


def test_modes_are_mass_normalised_and_diagonalise_K():
    M, C, K, B = random_model()
    omega, E = jv.StructuralModel(M=M, C=C, K=K, B=B).modes()
    E = np.asarray(E)
    np.testing.assert_allclose(E.T @ M @ E, np.eye(5), atol=1e-12)
    np.testing.assert_allclose(E.T @ K @ E, np.diag(np.asarray(omega) ** 2), atol=1e-11)


def test_eigenvalues_match_scipy_and_are_sorted():
    M, C, K, B = random_model()
    model = jv.StructuralModel(M=M, C=C, K=K, B=B)
    lam = np.asarray(model.eigenvalues())
    n = 5
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-np.linalg.solve(M, K), -np.linalg.solve(M, C)]])
    ref = sl.eigvals(A)
    # Same multiset.
    for z in ref:
        assert np.min(np.abs(lam - z)) <= 1e-10 * np.max(np.abs(ref))
    # Ascending |imag|, conjugate pairs adjacent with the negative imaginary part first.
    assert np.all(np.diff(np.abs(lam.imag)) >= -1e-12)
    np.testing.assert_allclose(lam[0::2], np.conj(lam[1::2]), rtol=1e-12)
    assert np.all(lam[0::2].imag <= 0)


def test_complex_modes_are_eigenvectors_of_the_state_matrix():
    M, C, K, B = random_model()
    model = jv.StructuralModel(M=M, C=C, K=K, B=B)
    lam, V = (np.asarray(q) for q in model.complex_modes())
    A = np.asarray(model.state_space()[0])
    np.testing.assert_allclose(A @ V, V * lam[None, :], atol=1e-10)
    np.testing.assert_allclose(lam, np.asarray(model.eigenvalues()), rtol=1e-12)
    # [a; lambda a] structure of Eq. (56).
    np.testing.assert_allclose(V[5:], V[:5] * lam[None, :], atol=1e-10)


def test_state_space_matrices_of_eqs_10_to_12():
    M, C, K, B = random_model()
    model = jv.StructuralModel(M=M, C=C, K=K, B=B)
    A, Bss = (np.asarray(q) for q in model.state_space())
    Minv = np.linalg.inv(M)
    np.testing.assert_allclose(A[:5, :5], 0)
    np.testing.assert_allclose(A[:5, 5:], np.eye(5))
    np.testing.assert_allclose(A[5:, :5], -Minv @ K, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(A[5:, 5:], -Minv @ C, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(Bss[:5], 0)
    np.testing.assert_allclose(Bss[5:], Minv @ B, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(model.mass_solve(B), Minv @ B, rtol=1e-12, atol=1e-14)


def test_state_space_model_from_structural_has_the_same_eigenvalues():
    M, C, K, B = random_model()
    model = jv.StructuralModel(M=M, C=C, K=K, B=B)
    ss = jv.StateSpaceModel.from_structural(model)
    np.testing.assert_allclose(ss.eigenvalues(), model.eigenvalues(), rtol=1e-11)
    np.testing.assert_allclose(ss.natural_frequencies(), model.natural_frequencies(), rtol=1e-11)
    assert isinstance(ss, jv.AbstractModel) and isinstance(model, jv.AbstractModel)


def test_damping_ratios_of_proportional_damping():
    # Chain: C = (c/k) K, so zeta_i = (c/k) omega_i / 2 for every underdamped mode.
    model = jv.systems.spring_mass_chain(n=3, m=1.0, k=4.0, c=0.1)
    w = np.asarray(model.natural_frequencies())
    zeta = np.asarray(model.damping_ratios())
    np.testing.assert_allclose(zeta[0::2], 0.1 / 4.0 * w / 2, rtol=1e-12)
    np.testing.assert_allclose(zeta[1::2], zeta[0::2], rtol=1e-12)


def test_defaults_and_dtypes():
    model = jv.StructuralModel(M=[[2, 0], [0, 1]], K=[[3, -1], [-1, 1]])
    assert model.M.dtype == jnp.float64 and model.K.dtype == jnp.float64
    np.testing.assert_array_equal(model.C, np.zeros((2, 2)))  # C=None: undamped
    np.testing.assert_array_equal(model.B, np.eye(2))  # B=None: every DOF forced
    assert (model.n, model.r) == (2, 2)
    one = jv.StructuralModel(M=np.eye(2), K=np.eye(2), B=[0.0, 1.0])
    assert one.B.shape == (2, 1) and one.r == 1


def test_non_symmetric_k_allowed_when_asked():
    K = np.array([[2.0, -1.0], [-0.5, 1.0]])
    with pytest.raises(ValueError, match="symmetric=False"):
        jv.StructuralModel(M=np.eye(2), K=K)
    model = jv.StructuralModel(M=np.eye(2), K=K, symmetric=False)
    np.testing.assert_allclose(model.K, K)
    # An identified (noisy) model skips the value checks altogether.
    jv.StructuralModel(M=-np.eye(2), K=K, check=False)


def test_model_builds_under_jit_and_differentiates():
    @jax.jit
    def lowest(k):
        return jv.StructuralModel(M=jnp.eye(2), K=k * jnp.array([[2.0, -1.0], [-1.0, 1.0]]))

    assert isinstance(lowest(1.0), jv.StructuralModel)
    # d omega_1 / dk = omega_1 / (2k): omega scales as sqrt(k).
    w1 = lambda k: jv.StructuralModel(
        M=jnp.eye(2), K=k * jnp.array([[2.0, -1.0], [-1.0, 1.0]])
    ).natural_frequencies()[0]
    np.testing.assert_allclose(jax.jit(jax.grad(w1))(3.0), w1(3.0) / 6.0, rtol=1e-10)


BAD = [
    # (kwargs, exception, message fragment)
    (dict(M=np.ones((2, 3)), K=np.eye(2)), ValueError, "`M` must be a square matrix"),
    (dict(M=np.ones(2), K=np.eye(2)), ValueError, "`M` must be a square matrix"),
    (dict(M=np.eye(2), K=np.eye(3)), ValueError, "`K` must be 2 x 2"),
    (dict(M=np.eye(2), K=np.eye(2), C=np.eye(3)), ValueError, "`C` must be 2 x 2"),
    (dict(M=np.eye(2), K=np.eye(2), B=np.ones((3, 1))), ValueError, "`B` must be n x r"),
    (dict(M=np.eye(2), K=np.eye(2), B=np.ones((2, 1, 1))), ValueError, "`B` must be n x r"),
    (dict(M=np.eye(2)), ValueError, "`K` is required"),
    (dict(M=None, K=np.eye(2)), ValueError, "`M` is required"),
    (dict(M=[[1.0, np.nan], [np.nan, 1.0]], K=np.eye(2)), ValueError, "`M` contains NaN"),
    (dict(M=np.eye(2), K=[[1.0, 0], [0, np.inf]]), ValueError, "`K` contains NaN or inf"),
    (dict(M=np.eye(2), K=np.eye(2), C=[[np.nan, 0], [0, 1]]), ValueError, "`C` contains NaN"),
    (dict(M=np.eye(2), K=np.eye(2), B=[[np.nan], [1.0]]), ValueError, "`B` contains NaN"),
    (dict(M=[[1.0, 0.5], [0.0, 1.0]], K=np.eye(2)), ValueError, "`M` must be symmetric"),
    (
        dict(M=np.eye(2), K=np.eye(2), C=[[1.0, 0.5], [0.0, 1.0]]),
        ValueError,
        "`C` must be symmetric",
    ),
    (dict(M=np.diag([1.0, -1.0]), K=np.eye(2)), ValueError, "`M` must be positive definite"),
    (dict(M=np.diag([1.0, 0.0]), K=np.eye(2)), ValueError, "`M` must be positive definite"),
    (dict(M=np.eye(2) * 1j, K=np.eye(2)), TypeError, "`M` must be real"),
    (
        dict(M=np.array([["a", "b"], ["c", "d"]]), K=np.eye(2)),
        TypeError,
        "`M` must be an array of real numbers, got ndarray of dtype <U1",
    ),
    (dict(M=object(), K=np.eye(2)), TypeError, "`M` must be"),
]


@pytest.mark.parametrize("kwargs, exc, msg", BAD)
def test_model_rejects_bad_input(kwargs, exc, msg):
    with pytest.raises(exc, match=msg):
        jv.StructuralModel(**kwargs)


def test_non_symmetric_m_rejected_even_with_symmetric_false():
    with pytest.raises(ValueError, match="`M` must be symmetric"):
        jv.StructuralModel(M=[[1.0, 0.5], [0.0, 1.0]], K=np.eye(2), symmetric=False)


def test_state_space_model_rejects_bad_shapes():
    with pytest.raises(ValueError, match="`MinvK` must be a square"):
        jv.StateSpaceModel(np.ones((2, 3)), np.eye(2), np.eye(2))
    with pytest.raises(ValueError, match="`MinvC` must be 2 x 2"):
        jv.StateSpaceModel(np.eye(2), np.eye(3), np.eye(2))
    with pytest.raises(ValueError, match="`D1` must have 2 rows"):
        jv.StateSpaceModel(np.eye(2), np.eye(2), np.eye(3))
