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


# --- scipy Rotation ------------------------------------------------------------------------


def test_scipy_rotation_in_and_out():
    rot = Rotation.from_rotvec([0.3, -0.2, 0.9])
    T = Similarity(rot, [1, 2, 3], 2.0)
    np.testing.assert_array_equal(T.R, rot.as_matrix())
    assert isinstance(T.rotation, Rotation)
    np.testing.assert_allclose(T.rotation.as_rotvec(), rot.as_rotvec(), atol=1e-15)
    assert Similarity.from_rotation(rot, [1, 2, 3], 2.0) == T
    assert Similarity(T.rotation, T.t, T.s) == T
    x = np.random.default_rng(1).normal(size=(5, 3))
    np.testing.assert_allclose(T.apply(x), 2.0 * rot.apply(x) + [1, 2, 3], atol=1e-14)
    assert Similarity.identity().rotation.magnitude() == 0.0


def test_scipy_rotation_misuse():
    with pytest.raises(ValueError, match=r"R must be a single rotation, got a stack of rotations of shape \(3,\); pick one, e\.g\. R\[0\]"):
        Similarity(Rotation.random(3, random_state=0), np.zeros(3))
    with pytest.raises(ValueError, match=r"R must be a single rotation, got a stack of rotations of shape \(1,\)"):
        Similarity(Rotation.from_quat([[0, 0, 0, 1]]), np.zeros(3))
    with pytest.raises(ValueError, match=r"R must be a 3x3 rotation matrix or a scipy Rotation, got the class Rotation \(an instance is needed\)"):
        Similarity(Rotation, np.zeros(3))
    rot = Rotation.from_rotvec([0.1, 0, 0])
    with pytest.raises(ValueError, match=r"t must have 3 elements, got a scipy Rotation; the rotation is the first argument: Similarity\(R, t, s\)"):
        Similarity(np.eye(3), rot)
    with pytest.raises(ValueError, match=r"s must be a finite positive number, got a scipy Rotation; the rotation is the first argument"):
        Similarity(np.eye(3), np.zeros(3), rot)
    with pytest.raises(ValueError, match=r"rotation must be a scipy Rotation, got ndarray; for a 3x3 matrix use Similarity\(R, t, s\)"):
        Similarity.from_rotation(np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match=r"R must be a single rotation"):
        Similarity.from_rotation(Rotation.random(2, random_state=0), np.zeros(3))


def test_argument_messages():
    z = np.zeros(3)
    with pytest.raises(ValueError, match=r"R must be a 3x3 rotation matrix or a scipy Rotation, got shape \(4, 4\); for a 4x4 homogeneous matrix use Similarity\.from_matrix\(M\)"):
        Similarity(np.eye(4), z)
    with pytest.raises(ValueError, match=r"R must be a 3x3 rotation matrix or a scipy Rotation, got shape \(9,\)$"):
        Similarity(np.eye(3).ravel(), z)
    with pytest.raises(ValueError, match=r"R must be a 3x3 rotation matrix or a scipy Rotation, got int"):
        Similarity(3, z)
    with pytest.raises(ValueError, match=r"R must be a 3x3 rotation matrix or a scipy Rotation, got str"):
        Similarity("identity", z)
    with pytest.raises(ValueError, match=r"R must be numeric, got dtype <U1"):
        Similarity(np.full((3, 3), "a"), z)
    with pytest.raises(ValueError, match=r"R must be real, got a complex array"):
        Similarity(np.eye(3) + 0j, z)
    with pytest.raises(ValueError, match=r"R contains NaN or Inf"):
        Similarity(np.full((3, 3), np.nan), z)
    with pytest.raises(ValueError, match=r"t must have 3 elements, got shape \(2,\)"):
        Similarity(np.eye(3), [1, 2])
    with pytest.raises(ValueError, match=r"t must be numeric, got dtype <U1"):
        Similarity(np.eye(3), ["a", "b", "c"])
    with pytest.raises(ValueError, match=r"t cannot be converted to a numeric array"):
        Similarity(np.eye(3), [1, [2, 3]])
    with pytest.raises(ValueError, match=r"t contains NaN or Inf"):
        Similarity(np.eye(3), [1, np.inf, 3])
    with pytest.raises(ValueError, match=r"s must be a finite positive number, got an array of shape \(2,\)"):
        Similarity(np.eye(3), z, [1.0, 2.0])
    with pytest.raises(ValueError, match=r"s must be numeric, got dtype <U1"):
        Similarity(np.eye(3), z, "2")  # no silent float("2")
    with pytest.raises(ValueError, match=r"s must be a finite positive number, got 0\.0"):
        Similarity(np.eye(3), z, 0)
    with pytest.raises(ValueError, match=r"s must be a finite positive number, got nan"):
        Similarity(np.eye(3), z, np.nan)
    # what is accepted: any real numeric input, a column or row t, numpy scalars and 0-d arrays for s
    T = Similarity(np.eye(3, dtype=int), np.zeros((3, 1), dtype=np.float32), np.array(2))
    assert T.s == 2.0 and T.t.shape == (3,) and T.R.dtype == np.float64
    assert Similarity(np.eye(3), [[1, 2, 3]], np.float32(0.5)).s == 0.5


def test_constructor_copies_its_inputs():
    R, t = np.eye(3), np.zeros(3)
    T = Similarity(R, t)
    R[0, 0] = t[0] = 5.0  # the caller's arrays stay theirs and writable
    assert T.R[0, 0] == 1.0 and T.t[0] == 0.0


# --- orthonormalize ------------------------------------------------------------------------


def test_rounded_and_float32_rotations_need_orthonormalize():
    rot = Rotation.from_rotvec([0.3, -0.2, 0.9])
    R = rot.as_matrix()
    for bad in (R.astype(np.float32), np.round(R, 6)):
        with pytest.raises(ValueError, match=r"R is not orthonormal \(max \|RᵀR - I\| = \d\.\d\de-0[78], expected <= 1e-09\); pass orthonormalize=True to project it onto the nearest rotation"):
            Similarity(bad, np.zeros(3))
        T = Similarity(bad, np.zeros(3), orthonormalize=True)
        assert np.abs(T.R.T @ T.R - np.eye(3)).max() < 1e-15 and np.linalg.det(T.R) > 0
        # the projection moves R by the size of the rounding, not more
        assert np.abs(T.R - R).max() < 2 * np.abs(bad - R).max()
        # the polar factor is the nearest orthogonal matrix: U·Vᵀ of the SVD
        U, _, Vt = np.linalg.svd(np.asarray(bad, dtype=float))
        np.testing.assert_allclose(T.R, U @ Vt, atol=1e-15)
    # an orthonormal R is projected onto itself (to rounding)
    np.testing.assert_allclose(Similarity(R, np.zeros(3), orthonormalize=True).R, R, atol=1e-15)
    np.testing.assert_allclose(Similarity(rot, np.zeros(3), orthonormalize=True).R, R, atol=1e-15)


def test_orthonormalize_refuses_what_is_not_a_rounded_rotation():
    R = Rotation.from_rotvec([0.3, -0.2, 0.9]).as_matrix()
    z = np.zeros(3)
    far = r"R is not orthonormal \(max \|RᵀR - I\| = .*, expected <= 1e-09\), and too far from any rotation for rounding \(orthonormalize=True projects only up to 0\.01\)"
    for ortho in (False, True):
        with pytest.raises(ValueError, match=far + "$"):
            Similarity(np.ones((3, 3)), z, orthonormalize=ortho)
        with pytest.raises(ValueError, match=far + "$"):
            Similarity(R + 0.02 * np.eye(3)[[1, 2, 0]], z, orthonormalize=ortho)
        with pytest.raises(ValueError, match=far + "; it looks like s·R with s = 2: pass the scale as s"):
            Similarity(2 * R, z, orthonormalize=ortho)
        with pytest.raises(ValueError, match=r"R is a reflection \(det = -1\), not a rotation: expected det = \+1"):
            Similarity(np.round(-R, 6), z, orthonormalize=ortho)
        with pytest.raises(ValueError, match=r"R is a reflection \(det = -1\), not a rotation"):
            Similarity(np.diag([1.0, 1.0, -1.0]), z, orthonormalize=ortho)
    # just inside the limit is still projected
    Similarity(R + 0.004 * np.eye(3)[[1, 2, 0]], z, orthonormalize=True)


def test_from_matrix_orthonormalize():
    T = Similarity.from_rotvec([1e-3, -2e-3, 0.5], [6378137.0, -12.5, 0.25], 1 + 3e-6)
    M = np.round(T.as_matrix(), 6)  # a 4x4 written to a file with 6 decimals
    with pytest.raises(ValueError, match=r"M\[:3, :3\] / s is not orthonormal \(max \|RᵀR - I\| = .*, expected <= 1e-09\); pass orthonormalize=True"):
        Similarity.from_matrix(M)
    back = Similarity.from_matrix(M, orthonormalize=True)
    assert np.abs(back.R.T @ back.R - np.eye(3)).max() < 1e-15
    np.testing.assert_allclose(back.R, T.R, atol=2e-6)
    np.testing.assert_array_equal(back.t, M[:3, 3])
    assert back.s == pytest.approx(T.s, abs=2e-6)
    back32 = Similarity.from_matrix(T.as_matrix().astype(np.float32), orthonormalize=True)
    np.testing.assert_allclose(back32.R, T.R, atol=1e-7)
    with pytest.raises(ValueError, match=r"M must be 4x4, got a scipy Rotation; use Similarity\(rotation, t, s\)"):
        Similarity.from_matrix(Rotation.identity())
    with pytest.raises(ValueError, match=r"M must be 4x4, got shape \(3, 3\)"):
        Similarity.from_matrix(np.eye(3))
    with pytest.raises(ValueError, match=r"M must be numeric, got dtype <U1"):
        Similarity.from_matrix(np.full((4, 4), "a"))


# --- operators -----------------------------------------------------------------------------


def test_matmul_composes_similarities_only():
    T = Similarity.from_rotvec([0.1, 0.2, 0.3], [1, 2, 3], 2.0)
    x = np.ones((4, 3))
    apply_hint = r"; to map points x use T\.apply\(x\)$"
    with pytest.raises(TypeError, match=r"^Similarity @ ndarray is not defined: @ composes two Similarity objects \(expected a Similarity, got ndarray\)" + apply_hint):
        T @ x
    with pytest.raises(TypeError, match=r"^ndarray @ Similarity is not defined: @ composes two Similarity objects \(expected a Similarity, got ndarray\)" + apply_hint):
        x @ T
    with pytest.raises(TypeError, match=r"^Similarity @ list is not defined: .*got list\)" + apply_hint):
        T @ [1.0, 2.0, 3.0]
    with pytest.raises(TypeError, match=r"^Similarity @ int is not defined: @ composes two Similarity objects \(expected a Similarity, got int\); to scale, compose with Similarity\(np\.eye\(3\), np\.zeros\(3\), s\)" + apply_hint):
        T @ 3
    with pytest.raises(TypeError, match=r"^int @ Similarity is not defined: .*got int\)"):
        3 @ T
    with pytest.raises(TypeError, match=r"^float64 @ Similarity is not defined: .*got float64\)"):
        np.float64(2.0) @ T
    rotation_hint = r"wrap the rotation as Similarity\(rotation, np\.zeros\(3\)\)$"
    with pytest.raises(TypeError, match=r"^Similarity @ Rotation is not defined: .*got a scipy Rotation\); " + rotation_hint):
        T @ Rotation.identity()
    with pytest.raises(TypeError, match=r"^Rotation @ Similarity is not defined: .*got a scipy Rotation\); " + rotation_hint):
        Rotation.identity() @ T
    with pytest.raises(TypeError, match=r"unsupported operand type\(s\) for @: 'Similarity' and 'str'"):
        T @ "x"  # other types keep Python's own message (and their chance to define __rmatmul__)
    # numpy does not broadcast over a Similarity as an object
    with pytest.raises(TypeError, match=r"unsupported operand type\(s\) for \*"):
        x * T
    assert (x == T) is False
    assert (T @ Similarity(Rotation.identity(), np.zeros(3))) == T


def test_apply_and_from_rotvec_messages():
    T = Similarity.identity()
    with pytest.raises(ValueError, match=r"points must be an array of shape \(\.\.\., 3\), got Similarity; compose transformations with a @ b"):
        T.apply(T)
    with pytest.raises(ValueError, match=r"points must be an array of shape \(\.\.\., 3\), got a scipy Rotation"):
        T.apply(Rotation.identity())
    with pytest.raises(ValueError, match=r"points must have a last dimension of 3, got shape \(\)"):
        T.apply(5.0)
    with pytest.raises(ValueError, match=r"points is required, got None"):
        T.apply(None)
    with pytest.raises(ValueError, match=r"points must be numeric, got dtype <U1"):
        T.apply(["a", "b", "c"])
    np.testing.assert_array_equal(T([[1, 2, 3]]), [[1.0, 2.0, 3.0]])
    with pytest.raises(ValueError, match=r"rotvec must have 3 elements, got shape \(2,\)"):
        Similarity.from_rotvec([1.0, 2.0], np.zeros(3))
    with pytest.raises(ValueError, match=r"rotvec must have 3 elements, got shape \(2, 3\)"):
        Similarity.from_rotvec(np.zeros((2, 3)), np.zeros(3))
    with pytest.raises(ValueError, match=r"rotvec must have 3 elements, got a scipy Rotation; use Similarity\(rotation, t, s\)"):
        Similarity.from_rotvec(Rotation.identity(), np.zeros(3))
    with pytest.raises(ValueError, match=r"rotvec contains NaN or Inf"):
        Similarity.from_rotvec([np.nan, 0, 0], np.zeros(3))
