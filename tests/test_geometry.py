import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from crdagger import geometry as g

finite = st.floats(-2.0, 2.0, allow_nan=False)
quats = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
    lambda q: np.linalg.norm(q) > 0.1
)


def _pose(xyz, q):
    return g.pose7_to_matrix(np.array([*xyz, *q]))


@settings(max_examples=200, deadline=None)
@given(st.lists(finite, min_size=3, max_size=3), quats)
def test_pose7_matrix_round_trip(xyz, q):
    T = _pose(xyz, q)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    T2 = g.pose7_to_matrix(g.matrix_to_pose7(T))
    np.testing.assert_allclose(T2, T, atol=1e-12)
    assert g.matrix_to_pose7(T)[3] >= 0  # canonical sign


@settings(max_examples=200, deadline=None)
@given(st.lists(finite, min_size=3, max_size=3), quats)
def test_pose9_round_trip_uses_first_two_rows(xyz, q):
    T = _pose(xyz, q)
    p9 = g.matrix_to_pose9(T)
    np.testing.assert_allclose(p9[3:6], T[0, :3])
    np.testing.assert_allclose(p9[6:9], T[1, :3])
    np.testing.assert_allclose(g.pose9_to_matrix(p9), T, atol=1e-12)


def test_pose9_orthonormalises_noisy_rows():
    rng = np.random.default_rng(0)
    p9 = g.matrix_to_pose9(_pose([0, 0, 0], [1, 0.2, -0.1, 0.3])) + rng.normal(0, 0.05, 9)
    R = g.pose9_to_matrix(p9)[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


@settings(max_examples=100, deadline=None)
@given(
    st.lists(finite, min_size=3, max_size=3), quats, st.lists(finite, min_size=3, max_size=3), quats
)
def test_relative_and_inverse(xa, qa, xb, qb):
    Ta, Tb = _pose(xa, qa), _pose(xb, qb)
    np.testing.assert_allclose(Ta @ g.relative(Ta, Tb), Tb, atol=1e-12)
    np.testing.assert_allclose(g.invert(Ta) @ Ta, np.eye(4), atol=1e-12)


def test_batched_shapes():
    rng = np.random.default_rng(1)
    q = Rotation.random(5, random_state=1).as_quat(scalar_first=True, canonical=True)
    p7 = np.concatenate([rng.normal(size=(5, 3)), q], axis=1).reshape(5, 1, 7)
    T = g.pose7_to_matrix(p7)
    assert T.shape == (5, 1, 4, 4)
    assert g.matrix_to_pose9(T).shape == (5, 1, 9)
    np.testing.assert_allclose(g.matrix_to_pose7(T), p7, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.lists(finite, min_size=3, max_size=3), quats, st.lists(finite, min_size=6, max_size=6))
def test_wrench_transform_preserves_power(xyz, q, w):
    """A wrench and a twist in two frames give the same power (the adjoint's defining property)."""
    T_a_b = _pose(xyz, q)
    w_b = np.array(w)
    twist_b = np.array([0.3, -0.2, 0.1, 0.5, 0.4, -0.6])
    twist_a = g.adjoint(T_a_b) @ twist_b
    w_a = g.transform_wrench(w_b, T_a_b)
    assert float(w_a @ twist_a) == pytest.approx(float(w_b @ twist_b), abs=1e-9)


def test_wrench_transform_closed_form():
    """A 10 N force along y at a point 0.1 m along x of frame a gives 1 N·m about z."""
    T_a_b = g.make_pose([0.1, 0, 0], np.eye(3))
    w_a = g.transform_wrench(np.array([0, 10.0, 0, 0, 0, 0]), T_a_b)
    np.testing.assert_allclose(w_a, [0, 10, 0, 0, 0, 1.0], atol=1e-12)


@pytest.mark.parametrize(
    "bad",
    [np.array([0, 0, 0, 0, 0, 0, 0.0]), np.array([np.nan, 0, 0, 1, 0, 0, 0]), np.zeros(6)],
)
def test_bad_pose7_is_refused(bad):
    with pytest.raises(ValueError):
        g.pose7_to_matrix(bad)


def test_degenerate_6d_rotation_is_refused():
    with pytest.raises(ValueError, match="parallel"):
        g.rotation_6d_to_matrix(np.array([1.0, 0, 0, 2.0, 0, 0]))
