"""LiDAR points in a camera image under one pose set: the overlay a calibration check looks at.

A scan is moved into the world with the pose set's `T_world_from_sensor` of the LiDAR at the scan time, then into the
camera with the inverse of the camera's pose at the image time, and through the camera's own model (distortion
included). Points are kept when they are in front of the camera, inside the lens's field of view (a distortion
polynomial folds points far outside it back into the image), inside the image and on no dynamic pixel.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import se3
from ..geometry.camera import CameraModel
from ..model import PoseSet

MIN_DEPTH_M = 0.5  # nearer points are the car's own body or noise
FOV_MARGIN = 0.02  # widening of the field-of-view box, in normalised image coordinates


@dataclass(frozen=True)
class Projection:
    """Points seen in an image: pixel `uv` (OpenCV convention: pixel centres at integers), camera `depth_m`
    (z; the distance for `mei` cameras, which see past 90°), and `index` into the points given; ordered far to
    near, so that drawing in order puts near points on top."""

    uv: np.ndarray  # (N, 2) float64
    depth_m: np.ndarray  # (N,) float64
    index: np.ndarray  # (N,) int64

    def __len__(self) -> int:
        return len(self.index)


def field_of_view(camera: CameraModel) -> tuple[float, float, float, float, float]:
    """(x_min, x_max, y_min, y_max, r_max) of the undistorted normalised coordinates of the image border, widened by
    `FOV_MARGIN`: the box and the radius inside which the lens model is used as calibrated."""
    w, h = camera.width, camera.height
    u = np.linspace(-0.5, w - 0.5, 33)
    v = np.linspace(-0.5, h - 0.5, 33)
    border = np.concatenate([np.c_[u, np.full_like(u, -0.5)], np.c_[u, np.full_like(u, h - 0.5)],
                             np.c_[np.full_like(v, -0.5), v], np.c_[np.full_like(v, w - 0.5), v]])
    xy = camera.unproject(border)[:, :2]
    return (float(xy[:, 0].min()) - FOV_MARGIN, float(xy[:, 0].max()) + FOV_MARGIN,
            float(xy[:, 1].min()) - FOV_MARGIN, float(xy[:, 1].max()) + FOV_MARGIN,
            float(np.hypot(xy[:, 0], xy[:, 1]).max()) + FOV_MARGIN)


def project_points(camera: CameraModel, T_world_from_camera: np.ndarray, points_world: np.ndarray,
                   mask: np.ndarray | None = None, min_depth_m: float = MIN_DEPTH_M,
                   max_depth_m: float | None = None) -> Projection:
    """The world points (N, 3) seen by `camera` at pose `T_world_from_camera`; `mask` (H, W) bool, True =
    dynamic, drops the points that land on a dynamic pixel."""
    p = se3.transform_points(se3.inverse(T_world_from_camera), np.asarray(points_world, dtype=np.float64)[:, :3])
    if camera.has_unit_z_rays:
        z = p[:, 2]
        keep = z > min_depth_m
        if max_depth_m is not None:
            keep &= z <= max_depth_m
        x_min, x_max, y_min, y_max, r_max = field_of_view(camera)
        xy = p[:, :2] / np.where(keep, z, 1.0)[:, None]
        keep &= (xy[:, 0] >= x_min) & (xy[:, 0] <= x_max) & (xy[:, 1] >= y_min) & (xy[:, 1] <= y_max)
        keep &= np.hypot(xy[:, 0], xy[:, 1]) <= r_max
    else:  # `mei`: distances instead of depths, the model's own domain instead of a calibrated box
        z = np.linalg.norm(p, axis=1)
        keep = (z > min_depth_m) & camera.project(p)[1]
        if max_depth_m is not None:
            keep &= z <= max_depth_m
    index = np.flatnonzero(keep)
    uv, _ = camera.project(p[index])
    inside = camera.in_image(uv)
    index, uv = index[inside], uv[inside]
    if mask is not None:
        col = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, camera.width - 1)
        row = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, camera.height - 1)
        static = ~np.asarray(mask, bool)[row, col]
        index, uv = index[static], uv[static]
    order = np.argsort(-z[index], kind="stable")
    return Projection(uv[order], z[index][order], index[order].astype(np.int64))


def nearest_frame(timestamps_ns: np.ndarray, t_ns: int) -> int:
    """Index of the timestamp nearest to `t_ns` (the earlier one on a tie)."""
    t = np.asarray(timestamps_ns, dtype=np.int64)
    j = int(np.searchsorted(t, int(t_ns)))
    if j == 0:
        return 0
    if j == len(t):
        return len(t) - 1
    return j - 1 if t_ns - t[j - 1] <= t[j] - t_ns else j


def covers(pose_set: PoseSet, sensor: str, t_ns: int) -> bool:
    """Whether the pose set has a pose of `sensor` at `t_ns` without holding an end pose."""
    trajectory = pose_set.sensor_trajectories.get(sensor, pose_set.trajectory)
    return trajectory.start_ns <= int(t_ns) <= trajectory.end_ns


def scan_in_world(scene, pose_set: PoseSet, lidar: str, i: int, points_lidar: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) float64 world points of scan `i` of `lidar`, posed by `pose_set` at the scan time; `points_lidar`:
    the scan already loaded (one load for several pose sets)."""
    t = int(scene.frames(lidar).timestamps_ns[i])
    T_world_from_lidar = pose_set.T_world_from_sensor(lidar, t)[0]
    points = scene.load_points(lidar, i) if points_lidar is None else points_lidar
    return se3.transform_points(T_world_from_lidar, points[:, :3].astype(np.float64))


def lidar_in_image(scene, pose_set: PoseSet, camera: str, i: int, lidar: str, mask: np.ndarray | None = None,
                   max_depth_m: float | None = None, points_lidar: np.ndarray | None = None
                   ) -> tuple[Projection, int]:
    """The projection of the `lidar` scan nearest in time to image `i` of `camera`, both posed by `pose_set`, and
    the scan's index; `points_lidar`: that scan already loaded."""
    t_image = int(scene.frames(camera).timestamps_ns[i])
    j = nearest_frame(scene.frames(lidar).timestamps_ns, t_image)
    points = scan_in_world(scene, pose_set, lidar, j, points_lidar)
    T_world_from_camera = pose_set.T_world_from_sensor(camera, t_image)[0]
    return project_points(scene.sensors[camera].camera, T_world_from_camera, points, mask,
                          max_depth_m=max_depth_m), j


__all__ = ["Projection", "covers", "field_of_view", "lidar_in_image", "nearest_frame", "project_points",
           "scan_in_world"]
