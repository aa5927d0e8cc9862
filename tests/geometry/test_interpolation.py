"""Pose interpolation: exact samples, linear + SLERP in between, outside policies, int64 ns precision."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drivepose.errors import DriveposeError
from drivepose.geometry import se3
from drivepose.geometry.interpolation import interpolate_poses
from drivepose.model import Trajectory

EPOCH = 1_600_000_000_123_456_789  # a realistic ns timestamp (2020)


def trajectory(n=6, dt_ns=100_000_000, start=EPOCH, seed=0):
    rng = np.random.default_rng(seed)
    t = start + np.arange(n, dtype=np.int64) * dt_ns + rng.integers(0, 1000, n)  # uneven by up to 1 us
    R = Rotation.from_rotvec(np.cumsum(rng.normal(size=(n, 3)) * 0.2, axis=0)).as_matrix()
    p = np.cumsum(rng.normal(size=(n, 3)) * 2.0, axis=0) + [4.0e5, 5.4e6, 30.0]  # UTM-like magnitudes
    return t, se3.make(R, p)


def test_exact_samples_bit_for_bit():
    t, T = trajectory()
    out = interpolate_poses(t, T, t)
    assert out.dtype == np.float64 and out.shape == T.shape
    assert np.array_equal(out, T)
    assert np.array_equal(interpolate_poses(t, T, int(t[3]))[0], T[3])


def test_midpoint_is_linear_plus_slerp():
    t = np.array([EPOCH, EPOCH + 200_000_000], dtype=np.int64)
    R0 = Rotation.from_euler("z", 10, degrees=True)
    R1 = Rotation.from_euler("z", 70, degrees=True)
    T = se3.make(np.stack([R0.as_matrix(), R1.as_matrix()]), np.array([[0.0, 0.0, 0.0], [10.0, -4.0, 2.0]]))
    q = np.array([EPOCH + 50_000_000, EPOCH + 100_000_000], dtype=np.int64)
    out = interpolate_poses(t, T, q)
    np.testing.assert_allclose(out[:, :3, 3], [[2.5, -1.0, 0.5], [5.0, -2.0, 1.0]], atol=1e-12)
    np.testing.assert_allclose(out[0, :3, :3], Rotation.from_euler("z", 25, degrees=True).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(out[1, :3, :3], Rotation.from_euler("z", 40, degrees=True).as_matrix(), atol=1e-12)
    assert se3.is_rigid(out, atol=1e-12).all()


def test_slerp_about_a_general_axis_and_uneven_spacing():
    t, T = trajectory()
    alpha = 0.3
    q = np.array([t[2] + int(round(alpha * (t[3] - t[2])))])
    a = (q[0] - t[2]) / (t[3] - t[2])
    out = interpolate_poses(t, T, q)[0]
    R_rel = Rotation.from_matrix(T[2, :3, :3].T @ T[3, :3, :3])
    expected_R = T[2, :3, :3] @ Rotation.from_rotvec(a * R_rel.as_rotvec()).as_matrix()
    np.testing.assert_allclose(out[:3, :3], expected_R, atol=1e-12)
    np.testing.assert_allclose(out[:3, 3], (1 - a) * T[2, :3, 3] + a * T[3, :3, 3], rtol=0, atol=1e-9)


def test_outside_range_raises_naming_the_time_or_clamps():
    t, T = trajectory()
    with pytest.raises(DriveposeError, match=f"time {int(t[-1]) + 1} ns is outside") as e:
        interpolate_poses(t, T, [t[0], t[-1] + 1], where="my/trajectory.npz")
    assert "my/trajectory.npz" in str(e.value)
    with pytest.raises(DriveposeError, match="outside"):
        interpolate_poses(t, T, t[0] - 1)
    out = interpolate_poses(t, T, [t[0] - 10**12, t[-1] + 10**12], outside="clamp")
    assert np.array_equal(out[0], T[0]) and np.array_equal(out[1], T[-1])
    with pytest.raises(ValueError, match="outside must be"):
        interpolate_poses(t, T, t, outside="wrap")


def test_single_sample_and_empty():
    t, T = trajectory(1)
    assert np.array_equal(interpolate_poses(t, T, [t[0], t[0]]), np.stack([T[0], T[0]]))
    assert np.array_equal(interpolate_poses(t, T, t[0] + 5, outside="clamp")[0], T[0])
    with pytest.raises(DriveposeError, match="empty"):
        interpolate_poses(np.zeros(0, np.int64), np.zeros((0, 4, 4)), [0])


def test_int64_ns_precision_at_realistic_epochs():
    """1 ns after a sample at 1.6e18 ns is not the sample (float64 seconds since 1970 would lose it)."""
    t = np.array([EPOCH, EPOCH + 100_000_000], dtype=np.int64)  # 100 ms apart
    T = se3.make(np.stack([np.eye(3)] * 2), np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0]]))  # 1000 m/s
    assert float(EPOCH) + 1.0 == float(EPOCH)  # the trap this guards against
    q = EPOCH + np.array([1, 7, 49_999_999, 99_999_999], dtype=np.int64)
    out = interpolate_poses(t, T, q)
    np.testing.assert_allclose(out[:, 0, 3], (q - EPOCH) * 1e-6, rtol=1e-12, atol=1e-12)  # 1 ns = 1 um here
    # hours-long drive: still sub-ns resolution relative to the first sample
    t_long = np.array([EPOCH, EPOCH + 3 * 3600 * 10**9], dtype=np.int64)
    out = interpolate_poses(t_long, T, [EPOCH + 3 * 3600 * 10**9 - 1])
    assert out[0, 0, 3] == pytest.approx(100.0 * (1 - 1 / (3 * 3600 * 10**9)), abs=1e-12)


def test_trajectory_at_uses_the_same_model():
    t, T = trajectory()
    traj = Trajectory(t, T)
    q = np.array([t[0], (t[1] + t[2]) // 2, t[-1]])
    assert np.array_equal(traj.at(q), interpolate_poses(t, T, q))
    with pytest.raises(DriveposeError, match="outside"):
        traj.at(t[-1] + 1)
    assert np.array_equal(traj.at(t[-1] + 1, outside="clamp")[0], T[-1])


def test_rotations_match_scipy_slerp_over_the_whole_trajectory():
    # interpolate_poses SLERPs only the queried segments; scipy's Slerp over every sample is the reference.
    from scipy.spatial.transform import Rotation, Slerp

    rng = np.random.default_rng(3)
    n = 200
    t = np.cumsum(rng.integers(50_000_000, 150_000_000, n)).astype(np.int64)
    R = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.3, (n, 3)), axis=0))
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = R.as_matrix()
    q = np.sort(rng.integers(t[0], t[-1], 500))
    expected = Slerp((t - t[0]) * 1e-9, R)((q - t[0]) * 1e-9).as_matrix()
    np.testing.assert_allclose(interpolate_poses(t, T, q)[:, :3, :3], expected, atol=1e-12)
    assert interpolate_poses(t, T, np.zeros(0, np.int64)).shape == (0, 4, 4)
