import numpy as np
import pytest

from common.geometry import (Pose, quat_conj, quat_from_rotvec, quat_mul, quat_normalize, quat_rotate,
                             quat_to_rot, quat_to_rotvec, quat_to_yaw, rot_to_quat, yaw_to_quat)


def random_quats(n, seed=0):
    rng = np.random.default_rng(seed)
    return quat_normalize(rng.normal(size=(n, 4)))


def test_rotation_matrices_are_orthonormal_with_det_one():
    R = quat_to_rot(random_quats(50))
    assert np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)


def test_rot_to_quat_inverts_quat_to_rot_including_half_turns():
    q = random_quats(200)
    half_turns = quat_normalize(np.array([[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 1, 1, 0]], float))
    q = np.concatenate([q, half_turns])
    back = rot_to_quat(quat_to_rot(q))
    # q and -q are the same rotation
    assert np.allclose(np.abs(np.sum(back * q, axis=-1)), 1.0, atol=1e-9)


def test_quat_mul_composes_rotations_like_matrix_products():
    a, b = random_quats(20, 1), random_quats(20, 2)
    assert np.allclose(quat_to_rot(quat_mul(a, b)), quat_to_rot(a) @ quat_to_rot(b), atol=1e-12)


def test_quat_rotate_agrees_with_matrix_and_conjugate_inverts():
    q = random_quats(30)
    v = np.random.default_rng(3).normal(size=(30, 3))
    rotated = quat_rotate(q, v)
    assert np.allclose(rotated, np.einsum("nij,nj->ni", quat_to_rot(q), v))
    assert np.allclose(quat_rotate(quat_conj(q), rotated), v)


def test_yaw_quaternion_turns_x_axis_to_heading_and_back():
    yaw = np.linspace(-3.0, 3.0, 13)
    q = yaw_to_quat(yaw)
    x_axis = quat_rotate(q, np.array([1.0, 0.0, 0.0]))
    assert np.allclose(x_axis, np.stack([np.cos(yaw), np.sin(yaw), 0 * yaw], -1))
    assert np.allclose(quat_to_yaw(q), yaw)


def test_rotvec_round_trip_and_small_angles():
    rv = np.random.default_rng(4).normal(size=(40, 3))
    rv = rv / np.linalg.norm(rv, axis=-1, keepdims=True) * np.linspace(0, 3.1, 40)[:, None]
    assert np.allclose(quat_to_rotvec(quat_from_rotvec(rv)), rv, atol=1e-9)
    tiny = np.array([1e-12, -2e-12, 0.0])
    assert np.allclose(quat_to_rotvec(quat_from_rotvec(tiny)), tiny, atol=1e-20)


def test_pose_transform_inverse_and_compose():
    a = Pose(np.array([1.0, 2.0, 3.0]), random_quats(1, 5)[0])
    b = Pose(np.array([-0.5, 0.2, 0.1]), random_quats(1, 6)[0])
    pts = np.random.default_rng(7).normal(size=(10, 3))
    assert np.allclose(a.inverse_transform(a.transform(pts)), pts)
    assert np.allclose(a.compose(b).transform(pts), a.transform(b.transform(pts)))
    assert np.allclose(a.inverse().transform(pts), a.inverse_transform(pts))
    assert np.allclose(a.rotation, quat_to_rot(a.q))


@pytest.mark.parametrize("p, q", [([0, 0], [1, 0, 0, 0]), ([0, 0, np.nan], [1, 0, 0, 0]),
                                  ([0, 0, 0], [2, 0, 0, 0]), ([0, 0, 0], [1, 0, 0])])
def test_pose_rejects_bad_input(p, q):
    with pytest.raises(ValueError, match="Pose"):
        Pose(np.array(p, float), np.array(q, float))


def test_bad_quaternion_shapes_are_rejected():
    with pytest.raises(ValueError, match=r"\(w, x, y, z\)"):
        quat_to_rot(np.zeros(3))
    with pytest.raises(ValueError, match="zero"):
        quat_normalize(np.zeros(4))
