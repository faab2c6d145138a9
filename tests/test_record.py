"""TimeRecord and SteadyStateRecord: conversions, derived views and shape checks."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxvib as jv

T = np.linspace(0.0, 1.0, 6)
X = np.arange(18.0).reshape(6, 3)


def test_time_record_converts_and_defaults():
    rec = jv.TimeRecord(t=[0, 1, 2], x=[1, 2, 3], f=[[0.5], [1.0], [2.0]])
    assert rec.t.dtype == jnp.float64 and rec.x.dtype == jnp.float64
    assert rec.x.shape == (3, 1) and (rec.m, rec.n) == (3, 1)
    np.testing.assert_array_equal(rec.B, np.eye(1))  # r == n: identity by default
    assert rec.v is None and rec.a is None and rec.weights is None
    assert jv.TimeRecord(t=T, a=X).B is None  # free response: no force, no B


def test_forces_are_f_times_b_transpose():
    B = np.array([[1.0], [0.0], [2.0]])
    f = np.linspace(0, 1, 6)[:, None]
    rec = jv.TimeRecord(t=T, x=X, f=f, B=B)
    np.testing.assert_allclose(rec.forces, f @ B.T)
    assert jv.TimeRecord(t=T, x=X).forces is None


def test_select_keeps_the_sensed_dofs():
    B = np.eye(3)[:, :2]
    rec = jv.TimeRecord(t=T, x=X, v=2 * X, f=X[:, :2], B=B, weights=np.ones(6))
    sub = rec.select([0, 2])
    np.testing.assert_array_equal(sub.x, X[:, [0, 2]])
    np.testing.assert_array_equal(sub.v, 2 * X[:, [0, 2]])
    np.testing.assert_array_equal(sub.B, B[[0, 2]])
    np.testing.assert_array_equal(sub.f, rec.f)
    np.testing.assert_array_equal(sub.weights, np.ones(6))


def test_require_names_what_is_missing():
    rec = jv.TimeRecord(t=T, x=X)
    rec.require("x", who="test")
    with pytest.raises(ValueError, match="test needs x, a in the record; missing: a"):
        rec.require("x", "a", who="test")


BAD_TIME = [
    (dict(t=T[::-1], x=X), "`t` must be strictly increasing"),
    (dict(t=np.r_[T[:3], T[2:5]], x=X), "`t` must be strictly increasing"),
    (dict(t=T[:, None], x=X), "`t` must be 1-dimensional"),
    (dict(t=T[:1], x=X[:1]), "at least 2 sample times"),
    (dict(t=np.r_[T[:5], np.nan], x=X), "`t` contains NaN"),
    (dict(t=T, x=X[:5]), r"`x` must have shape \(m, channels\) with m = len\(t\) = 6"),
    (dict(t=T, x=X, v=X[:, :2]), "`v` has 2 channels but the other responses have 3"),
    (dict(t=T, x=np.where(X > 10, np.nan, X)), "`x` contains NaN"),
    (dict(t=T, x=X, a=np.full((6, 3), np.inf)), "`a` contains NaN or inf"),
    (dict(t=T, f=X), "at least one of `x`, `v`, `a`"),
    (dict(t=T, x=X, f=X[:, :2]), "give `B`"),
    (dict(t=T, x=X, f=X[:, :2], B=np.ones((3, 3))), "`B` has 3 columns but `f` has 2"),
    (dict(t=T, x=X, f=X, B=np.ones((2, 3))), r"`B` must be \(n, r\) with n = 3"),
    (dict(t=T, x=X, weights=np.ones(5)), "`weights` must have one value per sample"),
    (dict(t=T, x=X, weights=-np.ones(6)), "`weights` must be non-negative"),
    (dict(t=T, x=np.ones((6, 3, 1))), "`x` must have shape"),
]


@pytest.mark.parametrize("kwargs, msg", BAD_TIME)
def test_time_record_rejects_bad_input(kwargs, msg):
    with pytest.raises(ValueError, match=msg):
        jv.TimeRecord(**kwargs)


def test_steady_state_record():
    w = np.array([0.5, 1.0])
    S, R = np.ones((2, 3)), np.arange(6.0).reshape(2, 3)
    rec = jv.SteadyStateRecord(w, S, 0 * S, R, -R)
    assert rec.n == 3 and rec.quantity == "x"
    np.testing.assert_array_equal(rec.B, np.eye(3))
    one = jv.SteadyStateRecord(w, np.ones(2), np.zeros(2), R, R, B=np.ones((3, 1)))
    assert one.force_sin.shape == (2, 1)


BAD_STEADY = [
    (dict(omega=[0.5, -1.0]), "positive excitation frequencies"),
    (dict(omega=[[0.5, 1.0]]), "`omega` must be 1-dimensional"),
    (dict(omega=[0.5, np.nan]), "`omega` contains NaN"),
    (dict(quantity="v"), "`quantity` must be one of"),
    (
        dict(force_sin=np.ones((3, 3))),
        r"`force_sin` must be \(K, channels\) with K = len\(omega\) = 2",
    ),
    (dict(force_cos=np.ones((2, 2))), "`force_sin` and `force_cos` must have the same shape"),
    (dict(response_cos=np.ones((2, 2))), "`response_sin` and `response_cos` must have the same"),
    (dict(response_sin=np.full((2, 3), np.nan)), "`response_sin` contains NaN"),
    (dict(B=np.ones((3, 2))), r"`B` must be \(n, r\) = \(3, 3\)"),
]


@pytest.mark.parametrize("change, msg", BAD_STEADY)
def test_steady_state_record_rejects_bad_input(change, msg):
    kwargs = dict(
        omega=[0.5, 1.0],
        force_sin=np.ones((2, 3)),
        force_cos=np.zeros((2, 3)),
        response_sin=np.ones((2, 3)),
        response_cos=np.ones((2, 3)),
    )
    kwargs.update(change)
    with pytest.raises(ValueError, match=msg):
        jv.SteadyStateRecord(**kwargs)


def test_steady_state_record_needs_b_when_r_differs_from_n():
    with pytest.raises(ValueError, match=r"`B` \(n x r = 3 x 1\) is required"):
        jv.SteadyStateRecord([0.5], [[1.0]], [[0.0]], np.ones((1, 3)), np.ones((1, 3)))
