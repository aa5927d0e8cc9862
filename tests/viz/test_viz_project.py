"""LiDAR points in camera images (`drivepose.viz.project`): the true pixel under the ground truth, a shift under a
perturbed calibration, the lens's field of view, masks, depth order, nearest scans."""
from __future__ import annotations

import numpy as np
import pytest
from viz_scene import posed_scene

from drivepose import open_scene
from drivepose.geometry.camera import CameraModel
from drivepose.viz.project import field_of_view, lidar_in_image, nearest_frame, project_points

STRONG_LENS = {"k1": -0.34, "k2": 0.0, "p1": 0.0, "p2": 0.0, "k3": 0.0}  # folds points near 60° onto the centre


def camera(distortion=None, width=320, height=240, f=250.0):
    K = np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    return CameraModel(width, height, K, "opencv" if distortion else "pinhole", distortion)


@pytest.mark.parametrize("distortion", [None, {"k1": -0.3, "k2": 0.08, "p1": 1e-3, "p2": -5e-4}],
                         ids=["pinhole", "opencv"])
def test_points_land_on_their_true_pixel_under_ground_truth_and_move_under_a_perturbed_calibration(tmp_path,
                                                                                                     distortion):
    path, truth = posed_scene(tmp_path / "scene", distortion)
    scene = open_scene(path)
    for i in (0, 3):
        uv_true, depth_true = truth[i]
        proj, scan = lidar_in_image(scene, scene.pose_set("ground_truth"), "cam_0", i, "lidar")
        assert scan == i and len(proj) == len(uv_true)  # every point seen
        np.testing.assert_allclose(proj.uv, uv_true[proj.index], atol=1e-2)
        np.testing.assert_allclose(proj.depth_m, depth_true[proj.index], atol=1e-4)
        moved, _ = lidar_in_image(scene, scene.pose_set("perturbed"), "cam_0", i, "lidar")
        shift = np.linalg.norm(moved.uv - uv_true[moved.index], axis=1)
        assert np.median(shift) > 1.0 and shift.min() > 0.1  # 0.5° and 5 cm at f = 256 px: pixels, not noise


def test_points_outside_the_lens_field_of_view_are_dropped_where_distortion_folds_them_in():
    cam = camera(STRONG_LENS)
    folded = np.array([[1.7, 0.0, 1.0]]) * 10.0  # 60° off axis: the polynomial maps it near the image centre
    uv, in_front = cam.project(folded)
    assert in_front[0] and cam.in_image(uv)[0]
    x_min, x_max, y_min, y_max, r_max = field_of_view(cam)
    assert x_max < 1.7 and r_max < 1.7
    inside = np.array([[0.2, 0.1, 1.0]]) * 10.0
    proj = project_points(cam, np.eye(4), np.r_[folded, inside])
    assert proj.index.tolist() == [1]
    np.testing.assert_allclose(proj.uv, cam.project(inside)[0])


def test_behind_near_far_and_masked_points_are_dropped_and_the_rest_ordered_far_to_near():
    cam = camera()
    points = np.array([[0.0, 0.0, -5.0],   # behind
                       [0.0, 0.0, 0.3],    # nearer than MIN_DEPTH_M
                       [0.1, 0.0, 5.0],    # kept
                       [0.5, 0.2, 20.0],   # kept, farther
                       [-2.5, -1.8, 5.0],  # on the masked top-left corner
                       [3.0, 0.0, 60.0]])  # beyond max_depth_m
    mask = np.zeros((cam.height, cam.width), bool)
    mask[:40, :40] = True
    uv_masked, _ = cam.project(points[4:5])
    assert mask[int(round(uv_masked[0, 1])), int(round(uv_masked[0, 0]))]
    proj = project_points(cam, np.eye(4), points, mask=mask, max_depth_m=50.0)
    assert proj.index.tolist() == [3, 2]  # far first: near points are drawn on top
    assert proj.depth_m.tolist() == [20.0, 5.0]
    assert project_points(cam, np.eye(4), points).index.tolist() == [5, 3, 2, 4]


def test_the_pose_moves_points_into_the_camera_frame():
    cam = camera()
    T_world_from_camera = np.eye(4)
    T_world_from_camera[:3, 3] = [100.0, 50.0, 2.0]
    proj = project_points(cam, T_world_from_camera, np.array([[100.0, 50.0, 12.0]]))
    np.testing.assert_allclose(proj.uv, [[cam.K[0, 2], cam.K[1, 2]]])
    assert proj.depth_m.tolist() == [10.0]


def test_nearest_frame():
    t = np.array([0, 100, 200, 300])
    assert [nearest_frame(t, x) for x in (-50, 0, 49, 50, 51, 260, 1000)] == [0, 0, 0, 0, 1, 3, 3]
