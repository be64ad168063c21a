"""The Similarity value type."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sim3fit import Similarity, rotation_angle, rotation_from_rotvec


def random_similarity(rng):
    return Similarity(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3) * 10, float(np.exp(rng.normal())))


def test_apply_inverse_compose_and_matrix():
    rng = np.random.default_rng(0)
    a, b = random_similarity(rng), random_similarity(rng)
    x = rng.normal(size=(7, 3))
    np.testing.assert_allclose(a.apply(x), a.s * x @ a.R.T + a.t)
    np.testing.assert_allclose(a.inverse().apply(a.apply(x)), x, atol=1e-12)
    np.testing.assert_allclose((a @ b).apply(x), a.apply(b.apply(x)), atol=1e-12)
    M = a.as_matrix()
    np.testing.assert_allclose(M @ np.c_[x, np.ones(7)].T, np.c_[a.apply(x), np.ones(7)].T, atol=1e-12)
    back = Similarity.from_matrix(M)
    np.testing.assert_allclose(back.R, a.R, atol=1e-14)
    np.testing.assert_allclose(back.t, a.t, atol=1e-14)
    assert back.s == pytest.approx(a.s, rel=1e-14)
    i = a @ a.inverse()
    np.testing.assert_allclose(i.as_matrix(), np.eye(4), atol=1e-12)
    assert a.apply(x[0]).shape == (3,)


def test_rotation_vector_and_axis_angle():
    w = np.array([0.3, -0.2, 0.9])
    T = Similarity.from_rotvec(w, [1, 2, 3], 2.0)
    np.testing.assert_allclose(T.rotvec, w, atol=1e-15)
    axis, angle = T.axis_angle
    assert angle == pytest.approx(np.linalg.norm(w))
    np.testing.assert_allclose(axis, w / np.linalg.norm(w))
    np.testing.assert_allclose(T.R, rotation_from_rotvec(w))
    assert rotation_angle(T.R) == pytest.approx(np.linalg.norm(w))
    near_pi = Similarity.from_rotvec([0, 0, np.pi - 1e-9], np.zeros(3))
    assert rotation_angle(near_pi.R) == pytest.approx(np.pi - 1e-9, abs=1e-12)
    assert Similarity.identity().axis_angle[1] == 0.0


def test_immutable_and_validated():
    T = Similarity.identity()
    with pytest.raises(AttributeError):
        T.s = 2.0
    with pytest.raises(ValueError):
        T.R[0, 0] = 2.0
    with pytest.raises(ValueError, match="M's 3x3 block has det <= 0"):
        Similarity.from_matrix(np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="last row"):
        Similarity.from_matrix(np.ones((4, 4)))
    with pytest.raises(ValueError, match="points must have a last dimension of 3"):
        T.apply(np.zeros((4, 2)))
    assert T == Similarity(np.eye(3), np.zeros(3), 1.0) and hash(T) == hash(Similarity.identity())
    assert "Similarity(s=1" in repr(T)
