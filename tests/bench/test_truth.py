"""The true-error columns in the metrics' own terms (`true_pixel_px`, `true_lidar_m`) on hand-made scenes whose
ground truth is exact: known perturbations of the ground-truth pose set give known displacements."""
from __future__ import annotations

import numpy as np
import pytest
from scene_helpers import EPOCH_NS, make_scene

from drivepose import dynamic, open_scene
from drivepose.bench.truth import LIDAR_ERROR, PIXEL_ERROR, TRUE_ERROR, true_errors, true_metrics
from drivepose.geometry import se3
from drivepose.model import Boxes
from drivepose.testing import minimal_scene

CAMERA, LIDAR = "cam_front", "lidar_top"  # the sensors of `minimal_scene`
FOCAL_PX = 30.0  # `minimal_scene`'s camera


@pytest.fixture(scope="module")
def narrow(tmp_path_factory):
    """`minimal_scene` with a 16 x 12 image at f = 30 px: every ray is within 11 deg of the optical axis, so a
    small rotation about the camera's x axis moves each pixel by f x angle to within 5 %."""
    return open_scene(minimal_scene(tmp_path_factory.mktemp("truth") / "narrow", frames=8, width=16, height=12))


def _errors(scene, estimate, mode="absolute"):
    return true_errors(scene, estimate, scene.pose_set("ground_truth"), None, 0.1, mode)


def _moved_extrinsic(scene, sensor, T_sensor_from_moved):
    ps = scene.pose_set("ground_truth").copy("moved")
    ps.extrinsics[sensor] = ps.extrinsics[sensor] @ T_sensor_from_moved
    return ps


def _moved_trajectory(scene, T_world_from_moved_world):
    ps = scene.pose_set("ground_truth").copy("moved")
    ps.trajectory.T_world_from_x[:] = T_world_from_moved_world @ ps.trajectory.T_world_from_x
    return ps


def _jittered_trajectory(scene, scale):
    """Ground truth with each rig pose moved by exp(scale x a fixed random twist): 1 cm and 1 mrad (0.057 deg)
    standard deviation per axis at scale 1."""
    ps = scene.pose_set("ground_truth").copy("jittered")
    xi = np.random.default_rng(3).normal(size=(len(ps.trajectory), 6)) * np.r_[np.full(3, 0.01), np.full(3, 1e-3)]
    ps.trajectory.T_world_from_x[:] = ps.trajectory.T_world_from_x @ se3.exp(scale * xi)
    return ps


def test_true_metrics_describe_every_column(narrow):
    errors = _errors(narrow, narrow.pose_set("original"))
    infos = true_metrics(0.1, "absolute")
    assert set(errors) == set(infos)
    assert (infos[PIXEL_ERROR].unit, infos[LIDAR_ERROR].unit) == ("px", "m")
    assert all(info.kind == "true" and not info.higher_is_better for info in infos.values())
    assert "alignment" in true_metrics(0.1, "aligned")[PIXEL_ERROR].description


def test_ground_truth_against_itself_is_exactly_zero(narrow):
    gt = narrow.pose_set("ground_truth")
    absolute = _errors(narrow, gt.copy("same"))
    assert absolute[PIXEL_ERROR] == 0.0 and absolute[LIDAR_ERROR] == 0.0
    aligned = _errors(narrow, gt.copy("same"), "aligned")
    assert aligned[PIXEL_ERROR] == pytest.approx(0.0, abs=1e-9)
    assert aligned[LIDAR_ERROR] == pytest.approx(0.0, abs=1e-9)


def test_camera_rotation_moves_pixels_by_focal_times_angle(narrow):
    # A rotation about the camera centre moves a projection independently of depth, by f x angle at the centre
    # and f x angle x (1 + y^2) at normalised height y (|y| <= 0.2 here): between 1 and 1.04 f x angle.
    angle = np.radians(0.2)
    moved = _moved_extrinsic(narrow, CAMERA, se3.from_rotvec_translation([angle, 0.0, 0.0], [0.0, 0.0, 0.0]))
    errors = _errors(narrow, moved)
    assert 1.0 <= errors[PIXEL_ERROR] / (FOCAL_PX * angle) <= 1.05
    assert errors[LIDAR_ERROR] == 0.0  # only the camera moved


def test_lidar_translation_moves_points_by_exactly_the_offset(narrow):
    offset = np.array([0.03, -0.06, 0.02])
    errors = _errors(narrow, _moved_extrinsic(narrow, LIDAR, se3.make(np.eye(3), offset)))
    assert errors[LIDAR_ERROR] == pytest.approx(np.linalg.norm(offset), abs=1e-6)
    assert errors[PIXEL_ERROR] == 0.0  # the static points are placed with the reference poses


def test_rigid_motion_of_the_trajectory_counts_only_in_absolute_mode(narrow):
    moved = _moved_trajectory(narrow, se3.random_perturbation(np.random.default_rng(0), 1.0, 0.3))
    absolute, aligned = _errors(narrow, moved), _errors(narrow, moved, "aligned")
    assert absolute[LIDAR_ERROR] > 0.2 and absolute[PIXEL_ERROR] > 0.3
    assert aligned[LIDAR_ERROR] < 1e-6 and aligned[PIXEL_ERROR] < 1e-6


def test_doubling_the_error_doubles_both_columns(narrow):
    once, twice = _errors(narrow, _jittered_trajectory(narrow, 1.0)), _errors(narrow, _jittered_trajectory(narrow, 2.0))
    assert once[LIDAR_ERROR] > 0.005 and once[PIXEL_ERROR] > 0.02
    assert twice[LIDAR_ERROR] / once[LIDAR_ERROR] == pytest.approx(2.0, rel=0.05)
    assert twice[PIXEL_ERROR] / once[PIXEL_ERROR] == pytest.approx(2.0, rel=0.05)


def test_columns_follow_the_subsequence_and_repeat_exactly(narrow):
    moved = _jittered_trajectory(narrow, 1.0)
    first, second = (true_errors(narrow, moved, narrow.pose_set("ground_truth"), sub) for sub in narrow.subsequences())
    assert first[LIDAR_ERROR] != second[LIDAR_ERROR]
    assert true_errors(narrow, moved, narrow.pose_set("ground_truth"), narrow.subsequences()[0]) == first


def test_a_scene_without_lidar_or_without_cameras_gives_none(tmp_path):
    no_lidar = open_scene(make_scene(tmp_path / "no_lidar", cameras=2, lidar=False))
    errors = _errors(no_lidar, no_lidar.pose_set("original"))
    assert errors[PIXEL_ERROR] is None and errors[LIDAR_ERROR] is None and errors[TRUE_ERROR] is not None
    no_camera = open_scene(make_scene(tmp_path / "no_camera", cameras=0))
    moved = _moved_extrinsic(no_camera, "lidar", se3.make(np.eye(3), [0.05, 0.0, 0.0]))
    errors = _errors(no_camera, moved)
    assert errors[PIXEL_ERROR] is None and errors[LIDAR_ERROR] == pytest.approx(0.05, abs=1e-6)


def test_points_inside_moving_boxes_are_left_out(tmp_path):
    # One moving 20 m box riding with the LiDAR, shifted forward: it holds part of each scan (points up to 20 m).
    n_frames = 5
    t = EPOCH_NS + np.arange(n_frames, dtype=np.int64) * 100_000_000
    probe = open_scene(make_scene(tmp_path / "probe", n_frames=n_frames))
    T_world_from_box = probe.pose_set("ground_truth").T_world_from_sensor("lidar", t) @ se3.make(np.eye(3), [12, 0, 0])
    boxes = Boxes(t, np.ones(n_frames, np.int64), T_world_from_box, np.full((n_frames, 3), 20.0),
                  np.ones(n_frames, bool), np.full(n_frames, "car"))
    scene = open_scene(make_scene(tmp_path / "boxed", n_frames=n_frames, boxes=boxes))
    gt = scene.pose_set("ground_truth")
    angle = np.radians(1.0)
    moved = _moved_extrinsic(scene, "lidar", se3.from_rotvec_translation([0.0, 0.0, angle], [0.0, 0.0, 0.0]))
    # a rotation by `angle` about the sensor z axis moves a point by 2 sin(angle / 2) x its distance to that axis
    kept, every = [], []
    for i, t_ns in enumerate(t):
        pts = scene.load_points("lidar", i)[:, :3].astype(np.float64)
        static = dynamic.points_outside_boxes(se3.transform_points(gt.T_world_from_sensor("lidar", t_ns)[0], pts),
                                              dynamic.boxes_at(scene.boxes(), int(t_ns)), 0.5)
        kept.append(pts[static])
        every.append(pts)
    kept_points, all_points = np.concatenate(kept), np.concatenate(every)
    assert 0 < len(kept_points) < len(all_points)
    expected = 2 * np.sin(angle / 2) * np.linalg.norm(kept_points[:, :2], axis=1).mean()
    with_every_point = 2 * np.sin(angle / 2) * np.linalg.norm(all_points[:, :2], axis=1).mean()
    assert abs(expected - with_every_point) > 1e-3
    assert _errors(scene, moved)[LIDAR_ERROR] == pytest.approx(expected, rel=1e-9)
