"""The pose model in time: per-sensor offsets, rolling-shutter lines, LiDAR point times and deskewing."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from drivepose.errors import DriveposeError
from drivepose.format.v1 import read_pose_set, write_pose_set
from drivepose.geometry import se3
from drivepose.geometry.interpolation import interpolate_poses
from drivepose.hashing import content_hash
from drivepose.model import PoseSet, Sensor, Trajectory
from drivepose.temporal import deskew, line_time_offsets_s, point_time_offsets_s

SPEED = 10.0  # m/s along x
YAW_RATE = 0.2  # rad/s


def _drive(n: int = 11, step_ns: int = 100_000_000) -> Trajectory:
    """A rig driving along x at 10 m/s while turning at 0.2 rad/s, sampled every 100 ms."""
    t = np.arange(n, dtype=np.int64) * step_ns
    s = t * 1e-9
    yaw = YAW_RATE * s
    R = np.stack([se3.from_rotvec_translation(np.array([0, 0, y]), np.zeros(3))[:3, :3] for y in yaw])
    return Trajectory(t, se3.make(R, np.stack([SPEED * s, np.zeros(n), np.zeros(n)], axis=1)))


def _pose_set(offsets=None) -> PoseSet:
    T_rig_from_cam = se3.from_rotvec_translation(np.array([0.0, 0.1, 0.0]), np.array([1.0, 0.2, 1.5]))
    return PoseSet("p", "lidar", {"lidar": np.eye(4), "cam": T_rig_from_cam}, _drive(),
                   time_offsets_ns=dict(offsets or {}))


def test_extrapolation_continues_the_end_segments():
    traj = _drive()
    before = interpolate_poses(traj.timestamps_ns, traj.T_world_from_x, np.array([-20_000_000]), "extrapolate")[0]
    after = interpolate_poses(traj.timestamps_ns, traj.T_world_from_x, np.array([1_030_000_000]), "extrapolate")[0]
    assert before[0, 3] == pytest.approx(-0.2, abs=1e-9)
    assert after[0, 3] == pytest.approx(10.3, abs=1e-9)
    yaw_after = math.atan2(after[1, 0], after[0, 0])
    assert yaw_after == pytest.approx(YAW_RATE * 1.03, abs=1e-9)


def test_time_offset_evaluates_the_rig_at_the_shifted_time():
    synced, shifted = _pose_set(), _pose_set({"cam": 20_000_000})
    t = np.array([300_000_000, 450_000_000])
    expected = synced.T_world_from_sensor("cam", t + 20_000_000)
    np.testing.assert_allclose(shifted.T_world_from_sensor("cam", t), expected, atol=1e-12)
    # The reference and other sensors are unaffected; the synchronised call is unchanged bit for bit.
    np.testing.assert_array_equal(shifted.T_world_from_sensor("lidar", t), synced.T_world_from_sensor("lidar", t))
    # Per-line times add to the offset; at the trajectory's end they extrapolate.
    within = np.array([-0.005, 0.005])
    np.testing.assert_allclose(shifted.T_world_from_sensor("cam", t, within_frame_s=within),
                               synced.T_world_from_sensor("cam", t + np.array([15_000_000, 25_000_000])), atol=1e-9)
    end = shifted.T_world_from_sensor("cam", np.array([1_000_000_000]))[0]
    assert np.isfinite(end).all()
    with pytest.raises(DriveposeError, match="outside the trajectory"):
        shifted.T_world_from_sensor("cam", np.array([2_000_000_000]))


def test_offsets_round_trip_and_old_files_open_unchanged(tmp_path):
    ps = _pose_set({"cam": -12_345_678})
    write_pose_set(tmp_path / "a", ps)
    assert read_pose_set(tmp_path / "a").time_offsets_ns == {"cam": -12_345_678}
    write_pose_set(tmp_path / "b", _pose_set())
    meta = json.loads((tmp_path / "b" / "pose_set.json").read_text())
    assert "time_offset_ns" not in meta  # a synchronised pose set's file is what it always was
    assert read_pose_set(tmp_path / "b").time_offsets_ns == {}
    assert content_hash(_pose_set({"cam": 0})) == content_hash(_pose_set())
    assert content_hash(ps) != content_hash(_pose_set())
    meta["time_offset_ns"] = {"cam": 0.5}
    (tmp_path / "b" / "pose_set.json").write_text(json.dumps(meta))
    with pytest.raises(DriveposeError, match="integer ns"):
        read_pose_set(tmp_path / "b")
    with pytest.raises(DriveposeError, match="unknown sensor"):
        _pose_set({"radar": 1})


def test_sensor_timing_fields_round_trip_and_default_to_todays_dict():
    K = np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
    cam = Sensor("cam", "camera", 100, 80, K)
    assert "readout_ns" not in cam.to_dict()
    rolling = Sensor("cam", "camera", 100, 80, K, readout_ns=30_000_000, readout_direction="left_to_right")
    assert Sensor.from_dict("cam", rolling.to_dict()).to_dict() == rolling.to_dict()
    lidar = Sensor("l", "lidar", motion_compensated=False, spin_period_ns=100_000_000, spin_direction=-1)
    back = Sensor.from_dict("l", lidar.to_dict())
    assert (back.motion_compensated, back.spin_period_ns, back.spin_direction) == (False, 100_000_000, -1)
    assert "motion_compensated" not in Sensor("l", "lidar").to_dict()
    with pytest.raises(DriveposeError, match="readout_direction"):
        Sensor("cam", "camera", 100, 80, K, readout_ns=1, readout_direction="diagonal")


def test_line_times_span_the_readout_around_the_middle_line():
    K = np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
    cam = Sensor("cam", "camera", 100, 80, K, readout_ns=40_000_000)
    times = line_time_offsets_s(cam, np.zeros(3), np.array([-0.5, 39.5, 79.5]))
    np.testing.assert_allclose(times, [-0.02, 0.0, 0.02], atol=1e-12)
    up = Sensor("cam", "camera", 100, 80, K, readout_ns=40_000_000, readout_direction="bottom_to_top")
    np.testing.assert_allclose(line_time_offsets_s(up, 0.0, 79.5), -0.02, atol=1e-12)
    np.testing.assert_array_equal(line_time_offsets_s(Sensor("g", "camera", 100, 80, K), 3.0, 4.0), 0.0)


def test_point_times_from_a_column_or_the_azimuth():
    columns = Sensor("l", "lidar", point_columns=("x", "y", "z", "time_offset_s"), motion_compensated=False)
    pts = np.array([[1, 0, 0, 0.01], [0, 1, 0, -0.02]], np.float32)
    np.testing.assert_allclose(point_time_offsets_s(columns, pts), [0.01, -0.02], atol=1e-7)
    assert point_time_offsets_s(Sensor("l", "lidar"), pts) is None  # compensated: one instant
    spin = Sensor("l", "lidar", motion_compensated=False, spin_period_ns=100_000_000)
    ahead, left, behind = [1, 0, 0], [0, 1, 0], [-1, 1e-6, 0]  # behind: the end of the spin
    times = point_time_offsets_s(spin, np.array([ahead, left, behind], np.float32))
    # The spin starts behind (azimuth pi) half a period before the stamp: ahead at the stamp, left 25 ms later.
    np.testing.assert_allclose(times, [0.0, 0.025, 0.05], atol=1e-6)
    with pytest.raises(DriveposeError, match="no time"):
        point_time_offsets_s(Sensor("l", "lidar", motion_compensated=False), pts)


def test_deskew_puts_a_smeared_sweep_back_into_the_frame_at_its_stamp():
    ps = _pose_set()
    stamp = 500_000_000
    world = np.array([[20.0, 3.0, 0.5], [7.0, -4.0, 1.0], [5.0, 8.0, -1.0]])
    times = np.array([-0.04, 0.0, 0.03])
    measured = []
    for p, dt in zip(world, times):  # each point in the sensor frame of its own instant
        T = ps.T_world_from_sensor("lidar", np.array([stamp + int(dt * 1e9)]))[0]
        measured.append(se3.inverse(T)[:3, :3] @ p + se3.inverse(T)[:3, 3])
    measured = np.asarray(measured)
    T_frame = ps.T_world_from_sensor("lidar", stamp)[0]
    expected = (se3.inverse(T_frame)[:3, :3] @ world.T).T + se3.inverse(T_frame)[:3, 3]
    np.testing.assert_allclose(deskew(measured, times, ps, "lidar", stamp), expected, atol=1e-6)
    assert np.abs(measured - expected).max() > 0.3  # the smear it removes (10 m/s x 40 ms)
    assert deskew(measured, None, ps, "lidar", stamp) is measured


def test_deskew_with_the_mean_motion_averages_out_per_frame_pose_noise():
    """`motion_window_s`: on a constant velocity and turn rate the mean motion is the trajectory's own; with a few
    centimetres of noise on every pose it stays close to the noise-free deskew, where the interpolation between
    neighbouring frames carries the noise into the sweep."""
    ps = _pose_set()
    stamp = 500_000_000
    rng = np.random.default_rng(0)
    points = rng.uniform(-30, 30, (500, 3))
    times = rng.uniform(-0.05, 0.05, 500)
    exact = deskew(points, times, ps, "lidar", stamp)
    np.testing.assert_allclose(deskew(points, times, ps, "lidar", stamp, motion_window_s=0.2), exact, atol=1e-9)
    noisy = ps.copy(name="noisy")
    T = noisy.trajectory.T_world_from_x
    T[:, :3, 3] += rng.normal(0.0, 0.03, (len(T), 3))  # 3 cm per frame and axis
    interpolated = deskew(points, times, noisy, "lidar", stamp)
    mean = deskew(points, times, noisy, "lidar", stamp, motion_window_s=0.3)

    def rms(a):
        return float(np.sqrt(np.mean(np.sum((a - exact) ** 2, axis=1))))

    assert rms(mean) < 0.6 * rms(interpolated)
    assert deskew(points, None, noisy, "lidar", stamp, motion_window_s=0.3) is points
