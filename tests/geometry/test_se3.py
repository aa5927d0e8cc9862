"""Numpy SE(3): inverse, composition, quaternion orders, exp/log, helpers."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drivepose.geometry import se3


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def random_T(rng, n=None, scale=10.0):
    shape = (n,) if n is not None else ()
    R = Rotation.random(n if n is not None else 1, random_state=int(rng.integers(1 << 31))).as_matrix()
    t = rng.normal(size=shape + (3,)) * scale
    return se3.make(R.reshape(shape + (3, 3)), t)


def test_make_and_identity():
    T = se3.make(np.eye(3), [1.0, 2.0, 3.0])
    assert T.shape == (4, 4) and np.array_equal(T[3], [0, 0, 0, 1]) and np.array_equal(T[:3, 3], [1, 2, 3])
    assert np.array_equal(se3.identity(), np.eye(4))
    assert se3.identity(3).shape == (3, 4, 4)
    # broadcasting: one rotation, many translations
    assert se3.make(np.eye(3), np.zeros((5, 3))).shape == (5, 4, 4)


def test_inverse_single_and_batch(rng):
    T = random_T(rng, 20)
    np.testing.assert_allclose(T @ se3.inverse(T), np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    np.testing.assert_allclose(se3.inverse(T), np.linalg.inv(T), atol=1e-12)
    np.testing.assert_allclose(se3.inverse(T[0]) @ T[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(se3.inverse(se3.inverse(T)), T, atol=1e-12)


def test_compose_and_naming_convention(rng):
    T_world_from_rig, T_rig_from_sensor = random_T(rng), random_T(rng)
    T_world_from_sensor = se3.compose(T_world_from_rig, T_rig_from_sensor)
    np.testing.assert_allclose(T_world_from_sensor, T_world_from_rig @ T_rig_from_sensor)
    p_sensor = rng.normal(size=(7, 3))
    np.testing.assert_allclose(se3.transform_points(T_world_from_sensor, p_sensor),
                               se3.transform_points(T_world_from_rig,
                                                    se3.transform_points(T_rig_from_sensor, p_sensor)),
                               atol=1e-12)
    # composition is associative and broadcasts over batches
    A, B, C = random_T(rng, 4), random_T(rng, 4), random_T(rng)
    np.testing.assert_allclose(se3.compose(A, B, C), (A @ B) @ C, atol=1e-12)
    np.testing.assert_allclose(se3.compose(A, B, C), A @ (B @ C), atol=1e-10)


def test_transform_points_batch(rng):
    T = random_T(rng, 3)
    p = rng.normal(size=(3, 5, 3))
    out = se3.transform_points(T, p)
    for b in range(3):
        h = np.concatenate([p[b], np.ones((5, 1))], axis=1) @ T[b].T
        np.testing.assert_allclose(out[b], h[:, :3], atol=1e-12)


def test_quaternion_orders_against_scipy(rng):
    R = Rotation.random(50, random_state=1)
    t = rng.normal(size=(50, 3))
    q_xyzw = R.as_quat()  # scipy is scalar-last
    q_wxyz = q_xyzw[:, [3, 0, 1, 2]]
    T = se3.make(R.as_matrix(), t)
    np.testing.assert_allclose(se3.from_quat_xyzw(q_xyzw, t), T, atol=1e-12)
    np.testing.assert_allclose(se3.from_quat_wxyz(q_wxyz, t), T, atol=1e-12)
    # the two orders are not interchangeable
    assert not np.allclose(se3.from_quat_wxyz(q_xyzw, t), T, atol=1e-3)
    out_wxyz = se3.to_quat_wxyz(T)
    assert (out_wxyz[:, 0] >= 0).all()
    sign = np.sign(q_wxyz[:, :1])
    np.testing.assert_allclose(out_wxyz, q_wxyz * sign, atol=1e-12)
    np.testing.assert_allclose(se3.to_quat_xyzw(T), (q_xyzw * sign), atol=1e-12)
    # a 90 degree yaw, written out by hand: w = cos(45), z = sin(45)
    Tz = se3.from_quat_wxyz(np.array([np.sqrt(0.5), 0, 0, np.sqrt(0.5)]), np.zeros(3))
    np.testing.assert_allclose(Tz[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    assert se3.to_quat_wxyz(Tz).shape == (4,)


def test_from_rotvec_translation(rng):
    rv, t = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    T = se3.from_rotvec_translation(rv, t)
    np.testing.assert_allclose(T[:, :3, :3], Rotation.from_rotvec(rv).as_matrix(), atol=1e-12)
    np.testing.assert_array_equal(T[:, :3, 3], t)  # R3 x SO3: translation taken as is


ANGLES = [0.0, 1e-12, 1e-8, 1e-5, 1e-3, 0.5, 2.0, np.pi - 1e-3, np.pi - 1e-6]


@pytest.mark.parametrize("angle", ANGLES)
def test_exp_log_round_trip(rng, angle):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    xi = np.concatenate([rng.normal(size=3), axis * angle])
    T = se3.exp(xi)
    assert se3.is_rigid(T, atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], Rotation.from_rotvec(axis * angle).as_matrix(), atol=1e-12)
    back = se3.log(T)
    # near pi the translation part is ill-conditioned in the rotation, so compare transforms as well
    np.testing.assert_allclose(back[3:], xi[3:], atol=1e-9)
    np.testing.assert_allclose(back[:3], xi[:3], atol=1e-6 if angle > 3 else 1e-10)
    np.testing.assert_allclose(se3.exp(back), T, atol=1e-10)


def test_exp_of_pure_translation_and_batch(rng):
    rho = rng.normal(size=3)
    np.testing.assert_allclose(se3.exp(np.r_[rho, 0, 0, 0]), se3.make(np.eye(3), rho), atol=0)
    xi = rng.normal(size=(4, 2, 6)) * 0.5
    T = se3.exp(xi)
    assert T.shape == (4, 2, 4, 4)
    np.testing.assert_allclose(se3.log(T), xi, atol=1e-10)


def test_exp_matches_matrix_exponential(rng):
    from scipy.linalg import expm

    xi = rng.normal(size=6)
    M = np.zeros((4, 4))
    M[:3, :3] = [[0, -xi[5], xi[4]], [xi[5], 0, -xi[3]], [-xi[4], xi[3], 0]]
    M[:3, 3] = xi[:3]
    np.testing.assert_allclose(se3.exp(xi), expm(M), atol=1e-10)


def test_rotation_angle_and_relative_error(rng):
    for deg in (0.0, 1e-6, 0.1, 45.0, 179.0):
        R = Rotation.from_rotvec(np.radians(deg) * np.array([0.0, 0.6, 0.8])).as_matrix()
        assert se3.rotation_angle_deg(R) == pytest.approx(deg, abs=1e-9)
    T_ref = random_T(rng, 5)
    delta = se3.random_perturbation(rng, 0.3, 0.05)
    rot, trans = se3.relative_error(T_ref @ delta, T_ref)
    np.testing.assert_allclose(rot, 0.3, atol=1e-9)
    np.testing.assert_allclose(trans, 0.05, atol=1e-12)


def test_random_perturbation_is_exact(rng):
    for _ in range(5):
        P = se3.random_perturbation(rng, 2.5, 0.1)
        assert se3.rotation_angle_deg(P) == pytest.approx(2.5, abs=1e-10)
        assert np.linalg.norm(P[:3, 3]) == pytest.approx(0.1, abs=1e-14)


def test_is_rigid_and_orthonormalize(rng):
    T = random_T(rng, 4)
    assert se3.is_rigid(T).all()
    bad = T.copy()
    bad[0, :3, :3] *= 1.01  # scaled
    bad[1, :3, 0] *= -1  # reflection
    bad[2, 3, 0] = 0.5  # projective row
    bad[3, 0, 0] = np.nan
    assert not se3.is_rigid(bad).any()
    assert not se3.is_rigid(np.full((4, 4), np.inf))
    noisy = T + rng.normal(size=T.shape) * 1e-4 * np.r_[1, 1, 1, 0][:, None]
    noisy[:, 3] = [0, 0, 0, 1]
    fixed = se3.orthonormalize(noisy)
    assert se3.is_rigid(fixed, atol=1e-12).all()
    np.testing.assert_allclose(fixed, T, atol=1e-3)
    # a reflection is projected to the nearest proper rotation (det +1)
    assert np.linalg.det(se3.orthonormalize(bad[1])[:3, :3]) == pytest.approx(1.0)
