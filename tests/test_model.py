"""The in-memory model: validation of trajectories and pose sets, sensors, subsequences, boxes."""
from __future__ import annotations

import numpy as np
import pytest

from drivepose.errors import DriveposeError
from drivepose.geometry import se3
from drivepose.model import Boxes, PoseSet, Sensor, Subsequence, Trajectory

T0 = 1_600_000_000_000_000_000


def poses(n, seed=0):
    rng = np.random.default_rng(seed)
    return se3.exp(rng.normal(size=(n, 6)))


def ts(n):
    return T0 + np.arange(n, dtype=np.int64) * 100_000_000


# --- Trajectory ------------------------------------------------------------------------------------------------

def test_trajectory_accepts_valid_input():
    tr = Trajectory(ts(4).astype(np.uint64), poses(4))
    assert tr.timestamps_ns.dtype == np.int64 and tr.T_world_from_x.dtype == np.float64
    assert len(tr) == 4 and tr.start_ns == T0 and tr.end_ns == T0 + 300_000_000


@pytest.mark.parametrize("bad, index", [([0, 1, 1, 2], 2), ([0, 2, 1, 3], 2), ([3, 2, 1, 0], 1)])
def test_non_increasing_timestamps(bad, index):
    with pytest.raises(DriveposeError, match=f"not strictly increasing at index {index}") as e:
        Trajectory(T0 + np.array(bad, dtype=np.int64), poses(4), where="traj.npz: timestamps_ns")
    assert "traj.npz: timestamps_ns" in str(e.value)


def test_float_or_2d_timestamps_are_refused():
    with pytest.raises(DriveposeError, match="1-D integer array of ns"):
        Trajectory(np.arange(3, dtype=np.float64), poses(3))
    with pytest.raises(DriveposeError, match="1-D integer"):
        Trajectory(np.arange(4, dtype=np.int64).reshape(2, 2), poses(4))


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_pose(value):
    T = poses(5)
    T[3, 1, 3] = value
    with pytest.raises(DriveposeError, match="pose 3 is not finite") as e:
        Trajectory(ts(5), T, where="my_file: T_world_from_rig")
    assert "my_file: T_world_from_rig" in str(e.value) and e.value.fix


@pytest.mark.parametrize("edit", ["scale", "reflect", "last_row", "shear"])
def test_non_rigid_pose(edit):
    T = poses(3)
    if edit == "scale":
        T[1, :3, :3] *= 1.001
    elif edit == "reflect":
        T[1, :3, 2] *= -1
    elif edit == "last_row":
        T[1, 3, 2] = 0.1
    else:
        T[1, 0, 1] += 1e-3
    with pytest.raises(DriveposeError, match="pose 1 is not a rigid transform"):
        Trajectory(ts(3), T)


def test_rigid_tolerance_accepts_float32_round_trip():
    T = poses(3).astype(np.float32).astype(np.float64)
    Trajectory(ts(3), T)


def test_wrong_pose_shape():
    with pytest.raises(DriveposeError, match=r"expected 3 4x4 poses, got shape \(2, 4, 4\)"):
        Trajectory(ts(3), poses(2))


def test_travelled_distance():
    T = se3.make(np.eye(3), np.array([[0, 0, 0], [3, 4, 0], [3, 4, 12], [3, 4, 12]], dtype=float))
    np.testing.assert_allclose(Trajectory(ts(4), T).travelled_distance(), [0, 5, 17, 17])
    np.testing.assert_allclose(Trajectory(ts(4), T).positions, T[:, :3, 3])


# --- PoseSet ---------------------------------------------------------------------------------------------------

def pose_set(name="p"):
    ext = {"lidar": se3.identity(), "cam": se3.exp(np.array([0.1, 0.2, 0.3, 0.01, -0.02, 0.03]))}
    return PoseSet(name, "lidar", ext, Trajectory(ts(5), poses(5)))


def test_pose_set_composes_world_from_sensor():
    ps = pose_set()
    q = ts(5)[1:4] + 50_000_000
    np.testing.assert_allclose(ps.T_world_from_sensor("cam", q), ps.T_world_from_rig(q) @ ps.extrinsics["cam"])
    assert ps.sensors == ["lidar", "cam"]
    # T_rig_from_sensor returns a copy: editing it does not change the pose set
    ps.T_rig_from_sensor("cam")[0, 3] = 99.0
    assert ps.extrinsics["cam"][0, 3] != 99.0


def test_pose_set_sensor_override():
    ps = pose_set()
    T_override = poses(3, seed=3)
    ps.sensor_trajectories["cam"] = Trajectory(ts(3), T_override)
    np.testing.assert_array_equal(ps.T_world_from_sensor("cam", ts(3)), T_override)
    np.testing.assert_array_equal(ps.T_world_from_sensor("lidar", ts(3)), ps.T_world_from_rig(ts(3)))


def test_pose_set_validation():
    with pytest.raises(DriveposeError, match="reference sensor 'radar' has no extrinsic"):
        PoseSet("p", "radar", {"lidar": np.eye(4)}, Trajectory(ts(2), poses(2)))
    bad = np.eye(4)
    bad[0, 0] = np.nan
    with pytest.raises(DriveposeError, match=r"not finite") as e:
        PoseSet("p", "lidar", {"lidar": np.eye(4), "cam": bad}, Trajectory(ts(2), poses(2)))
    assert "T_rig_from_sensor[cam]" in str(e.value)
    skewed = np.eye(4)
    skewed[0, 1] = 0.2
    with pytest.raises(DriveposeError, match="not a rigid transform"):
        PoseSet("p", "lidar", {"lidar": skewed}, Trajectory(ts(2), poses(2)))
    with pytest.raises(DriveposeError, match="has no sensor 'radar'") as e:
        pose_set().T_rig_from_sensor("radar")
    assert "lidar" in e.value.fix


def test_pose_set_copy_is_independent():
    ps = pose_set()
    ps.sensor_trajectories["cam"] = Trajectory(ts(3), poses(3, seed=4))
    cp = ps.copy("q", note="x")
    assert cp.name == "q" and cp.metadata["note"] == "x" and ps.metadata == {}
    cp.extrinsics["cam"][0, 3] += 1
    cp.trajectory.T_world_from_x[0, 0, 3] += 1
    cp.sensor_trajectories["cam"].T_world_from_x[0, 0, 3] += 1
    assert not np.array_equal(cp.extrinsics["cam"], ps.extrinsics["cam"])
    assert not np.array_equal(cp.trajectory.T_world_from_x, ps.trajectory.T_world_from_x)
    assert not np.array_equal(cp.sensor_trajectories["cam"].T_world_from_x,
                              ps.sensor_trajectories["cam"].T_world_from_x)


# --- Sensor, Subsequence, Boxes -------------------------------------------------------------------------------

def test_sensor_validation_and_round_trip():
    K = [[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]]
    cam = Sensor("cam", "camera", 100, 80, K, distortion={"k1": -0.1})
    assert cam.camera_model == "opencv" and cam.K.shape == (3, 3)
    assert Sensor("c", "camera", 100, 80, K).camera_model == "pinhole"
    back = Sensor.from_dict("cam", cam.to_dict())
    assert back.to_dict() == cam.to_dict()
    assert cam.camera.project(np.array([[0.0, 0.0, 1.0]]))[0].tolist() == [[50.0, 40.0]]
    lidar = Sensor("lidar", "lidar", point_columns=("x", "y", "z", "intensity"))
    assert Sensor.from_dict("lidar", lidar.to_dict()) == lidar
    with pytest.raises(DriveposeError, match="unknown sensor kind 'radar'"):
        Sensor("r", "radar")
    with pytest.raises(DriveposeError, match="needs width, height and K"):
        Sensor("c", "camera", 100, 80)
    with pytest.raises(DriveposeError, match="is a lidar, not a camera"):
        _ = lidar.camera


def test_subsequence_contains_and_round_trip():
    s = Subsequence("000", T0, T0 + 10, 50.0, 3, 9)
    assert s.contains(np.array([T0 - 1, T0, T0 + 10, T0 + 11])).tolist() == [False, True, True, False]
    assert Subsequence.from_dict(s.to_dict()) == s


def test_boxes_select_and_at_time():
    b = Boxes(np.array([10, 10, 20]), np.array([1, 2, 1]), np.stack([np.eye(4)] * 3), np.ones((3, 3)),
              np.array([True, False, True]), np.array(["car", "sign", "car"]))
    assert len(b) == 3 and len(Boxes.empty()) == 0
    assert b.at_time(10).instance_ids.tolist() == [1, 2]
    assert b.at_time(15, tolerance_ns=5).instance_ids.tolist() == [1, 2, 1]
    assert b.select(b.moving).timestamps_ns.tolist() == [10, 20]
