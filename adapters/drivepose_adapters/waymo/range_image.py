"""Waymo range images -> points, in numpy (the math of waymo_open_dataset's range_image_utils / lidar_utils).

```
incl    = beam_inclination.values, or min + (arange(H) + 0.5) / H * (max - min) when they are null; reversed so
          row 0 is the highest beam
az_corr = atan2(E[1, 0], E[0, 0])                  E = LiDAR extrinsic, T_vehicle_from_lidar
azimuth = ((arange(W, 0, -1) - 0.5) / W * 2 - 1) * pi - az_corr
p       = r * (cos az cos incl, sin az cos incl, sin incl)       (LiDAR frame)
p_vehicle = E @ p
TOP LiDAR (per-pixel pose, rolling-scan compensation): P_pixel = [Rz(yaw) Ry(pitch) Rx(roll) | x y z] is
          vehicle -> world when that pixel was measured; p_world = P_pixel @ p_vehicle and the point is brought
          back into the vehicle frame of the frame pose: p_vehicle = inv(frame_pose) @ p_world
points  = pixels with range > 0
```
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from drivepose.errors import DriveposeError
from drivepose.geometry import se3


def beam_inclinations(height: int, values, minimum: float | None, maximum: float | None, where: str) -> np.ndarray:
    """(H,) inclinations (rad) of the range image rows, row 0 = the highest beam."""
    if values is not None and len(values) > 0:
        incl = np.asarray(values, dtype=np.float64)
        if incl.shape != (height,):
            raise DriveposeError(f"{len(incl)} beam inclinations for a range image of {height} rows", where,
                                 "check the lidar_calibration and lidar files of this context")
    else:
        if minimum is None or maximum is None or not (np.isfinite(minimum) and np.isfinite(maximum)):
            raise DriveposeError("no beam inclinations (values, min and max are null)", where,
                                 "re-download lidar_calibration")
        incl = minimum + (np.arange(height) + 0.5) / height * (maximum - minimum)
    return incl[::-1].copy()


def azimuths(width: int, T_vehicle_from_lidar: np.ndarray) -> np.ndarray:
    """(W,) azimuths (rad) of the range image columns in the LiDAR frame."""
    E = np.asarray(T_vehicle_from_lidar, dtype=np.float64)
    correction = np.arctan2(E[1, 0], E[0, 0])
    ratios = (np.arange(width, 0, -1, dtype=np.float64) - 0.5) / width
    return (ratios * 2.0 - 1.0) * np.pi - correction


def pixel_pose_matrices(pose: np.ndarray) -> np.ndarray:
    """(N, 4, 4) vehicle -> world from per-pixel [roll, pitch, yaw, x, y, z] rows (N, 6)."""
    pose = np.asarray(pose, dtype=np.float64)
    R = Rotation.from_euler("ZYX", pose[:, [2, 1, 0]]).as_matrix()  # Rz(yaw) @ Ry(pitch) @ Rx(roll)
    return se3.make(R, pose[:, 3:6])


def range_image_to_points(ri: np.ndarray, T_vehicle_from_lidar: np.ndarray, inclinations: np.ndarray,
                          pixel_pose: np.ndarray | None = None, T_world_from_vehicle: np.ndarray | None = None
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points of one range image (H, W, C >= 1; channel 0 = range) in the LiDAR frame of the frame pose.

    Returns (points (N, 3) float64, the other channels of those pixels (N, C - 1), pixel mask (H, W)). With a
    per-pixel pose (H, W, 6) the points are rolling-scan compensated: measured at each pixel's own vehicle pose,
    returned in the LiDAR frame at `T_world_from_vehicle` (the frame's vehicle pose), i.e.
    `T_world_from_vehicle @ T_vehicle_from_lidar @ p` is the point in the world.
    """
    ri = np.asarray(ri)
    H, W = ri.shape[:2]
    r = ri[..., 0].astype(np.float64)
    mask = r > 0
    E = np.asarray(T_vehicle_from_lidar, dtype=np.float64)
    az = azimuths(W, E)[None, :]
    incl = np.asarray(inclinations, dtype=np.float64)[:, None]
    x = np.cos(az) * np.cos(incl) * r
    y = np.sin(az) * np.cos(incl) * r
    z = np.broadcast_to(np.sin(incl), (H, W)) * r
    p = np.stack([x[mask], y[mask], z[mask]], axis=-1)
    features = ri[mask][:, 1:].astype(np.float64)
    if pixel_pose is None:
        return p, features, mask
    if T_world_from_vehicle is None:
        raise DriveposeError("a per-pixel pose needs the frame's vehicle pose", "range image conversion")
    P = pixel_pose_matrices(np.asarray(pixel_pose)[mask])
    p_vehicle = p @ E[:3, :3].T + E[:3, 3]
    p_world = np.einsum("nij,nj->ni", P[:, :3, :3], p_vehicle) + P[:, :3, 3]
    T_lidar_from_world = se3.inverse(np.asarray(T_world_from_vehicle, dtype=np.float64) @ E)
    return se3.transform_points(T_lidar_from_world, p_world), features, mask
