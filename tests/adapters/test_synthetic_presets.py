"""The dataset-shaped synthetic presets: rigs, rates, triggers, drive lengths, pose-error kinds, calibration levels."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drivepose.format.v1 import open_scene
from drivepose.geometry import se3
from drivepose.progress import NullProgress
from drivepose.subsequences import frames_trajectory, split_by_distance
from drivepose_adapters.synthetic import SyntheticAdapter, rig
from drivepose_adapters.synthetic.adapter import build
from drivepose_adapters.synthetic.config import Config, resolve
from drivepose_adapters.synthetic.rigs import DATASET_RIGS

# name -> (cameras, native sizes, LiDAR beams, LiDAR rate, reference sensor)
EXPECTED = {
    "kitti360": (["image_00", "image_01"], {(1408, 376)}, 64, 10.0, "velodyne"),
    "nuscenes": (["CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK_RIGHT", "CAM_BACK"],
                 {(1600, 900)}, 32, 20.0, "LIDAR_TOP"),
    "pandaset": (["front_camera", "front_left_camera", "left_camera", "back_camera", "right_camera",
                  "front_right_camera"], {(1920, 1080)}, 64, 10.0, "pandar64"),
    "waymo": (["FRONT", "FRONT_LEFT", "FRONT_RIGHT", "SIDE_LEFT", "SIDE_RIGHT"], {(1920, 1280), (1920, 886)}, 64,
              10.0, "TOP"),
}


@pytest.fixture(scope="module")
def models():
    return {name: build(resolve(Config(preset=name))) for name in EXPECTED}


@pytest.mark.parametrize("name", list(EXPECTED))
def test_rig_matches_the_dataset(models, name):
    cameras, sizes, beams, rate, reference = EXPECTED[name]
    m = models[name]
    cams = [s for s in m.sensors if s.kind == "camera"]
    assert [s.name for s in cams] == cameras
    assert {(s.width, s.height) for s in cams} == sizes
    assert m.rig.lidar.beams == beams and m.rig.lidar.name == reference == m.ground_truth.reference_sensor
    assert np.median(np.diff(m.lidar_ns)) == pytest.approx(1e9 / rate, rel=1e-3)
    for cam in m.rig.cameras:  # the camera looks where the rig says (yaw of its optical axis in the rig frame)
        z_rig = m.ground_truth.extrinsics[cam.name][:3, 2]
        yaw = np.degrees(np.arctan2(z_rig[1], z_rig[0]))
        assert abs((yaw - cam.yaw_deg + 180) % 360 - 180) < 1.0


@pytest.mark.parametrize("name", list(EXPECTED))
def test_drive_holds_the_papers_subsequences(models, name):
    m = models[name]
    c = m.config
    subs = split_by_distance(frames_trajectory(m.original, m.lidar_ns), c.subsequence_length_m, first_index=0,
                             overlap_m=0.0)
    assert len(subs) == (1 if name == "pandaset" else 3)
    assert c.subsequence_length_m == {"kitti360": 50.0, "nuscenes": 30.0, "pandaset": 78.0, "waymo": 50.0}[name]


def test_camera_triggers(models):
    k = models["kitti360"]
    for ts in k.camera_ns.values():  # triggered with the LiDAR: at the sweep time, within the +-0.3 ms jitter
        assert np.abs(ts - k.lidar_ns[: len(ts)]).max() <= 300_000
    n = models["nuscenes"]
    front, back = n.camera_ns["CAM_FRONT"], n.camera_ns["CAM_BACK"]
    assert 1e9 / np.median(np.diff(front)) == pytest.approx(12.0, rel=0.25)  # 12 Hz cameras among 20 Hz sweeps
    assert len(front) < 0.7 * len(n.lidar_ns)
    # the spinning LiDAR passes the back camera half a turn (25 ms at 20 Hz) after the front one
    offset = ((back[:, None] - n.lidar_ns[None, :]) % 50_000_000).min(axis=1)
    assert np.median(offset) == pytest.approx(25e6, abs=0.5e6)
    keyframes = rig.keyframes(n.lidar_ns, n.camera_ns, n.rig)  # 2 Hz keyframes: every 10th sweep
    assert set(np.diff(keyframes["LIDAR_TOP"])) == {10} and len(keyframes["CAM_FRONT"]) == len(keyframes["LIDAR_TOP"])
    p = models["pandaset"]  # offset in time from the LiDAR: every camera its own delay
    delays = {name: np.median(ts - p.lidar_ns[: len(ts)]) for name, ts in p.camera_ns.items()}
    assert len({round(d / 1e6) for d in delays.values()}) == len(delays)


def test_pose_errors_of_the_datasets_kind(models):
    n = models["nuscenes"]
    T = n.original.trajectory.T_world_from_x
    _, pitch, roll = Rotation.from_matrix(T[:, :3, :3]).as_euler("ZYX").T
    assert np.abs(T[:, 2, 3]).max() == 0.0 and np.abs(roll).max() < 1e-9 and np.abs(pitch).max() < 1e-9
    k = models["kitti360"]
    rot, trans = se3.relative_error(k.original.trajectory.T_world_from_x, k.ground_truth.trajectory.T_world_from_x)
    assert 0.02 < rot.max() <= 0.15 and trans.max() > 0.05  # 6-DoF drift (0.1 deg) and jitter


@pytest.mark.parametrize("level, expected", [("factory", (0.5, 0.05)), ("broken", (2.0, 0.20))])
def test_calibration_levels(level, expected):
    m = build(resolve(Config(preset="kitti360-tiny", calibration_error=level)))
    for delta in m.extrinsic_deltas.values():
        rot, trans = se3.relative_error(delta, np.eye(4))
        assert rot == pytest.approx(expected[0], abs=1e-9) and trans == pytest.approx(expected[1], abs=1e-9)


def test_generic_presets_keep_their_values():
    c = resolve(Config(preset="default"))
    assert (c.width, c.height, c.hfov_deg, c.extrinsic_rotation_deg, c.extrinsic_translation_m) == \
        (240, 160, 70.0, 2.0, 0.20)
    assert c.dataset is None and not any(v for k, v in vars(c.realism).items() if k != "exposure_time_ms")


@pytest.mark.parametrize("name", list(EXPECTED))
def test_tiny_variant_converts_with_each_cameras_size(tmp_path, name):
    out = tmp_path / name
    SyntheticAdapter(Config(preset=f"{name}-tiny")).convert(None, None, out, NullProgress())
    scene = open_scene(out)
    cameras, sizes, _, _, reference = EXPECTED[name]
    assert scene.cameras() == cameras and scene.reference_sensor == reference
    assert {(scene.sensors[c].width, scene.sensors[c].height) for c in scene.cameras()} == \
        {(round(w * 0.1), round(h * 0.1)) for w, h in sizes}
    assert scene.meta["source"]["dataset"] == name and scene.meta["source"]["image_scale"] == 0.1
    assert len(scene.subsequences()) >= 2
    assert all(len(scene.frames(c).timestamps_ns) > 0 for c in scene.cameras())
    assert set(DATASET_RIGS) == set(EXPECTED)
