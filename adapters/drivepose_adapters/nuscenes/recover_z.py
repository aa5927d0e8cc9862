"""`--recover-z kiss-icp`: height, roll and pitch of the nuScenes ego poses from KISS-ICP LiDAR odometry.

nuScenes localisation is 2-D: every `ego_pose` has z = 0 and only a yaw. Here KISS-ICP (the `kiss-icp` package,
through `drivepose.odometry.kiss_icp_odometry`) registers the scene's LIDAR_TOP sweeps (keyframes and sweeps, in
time order; the scans are already motion compensated, so KISS-ICP's deskewing is off). Its poses
`T_lidar0_from_lidar` give the ego motion relative to the first sweep,
`T_ego0_from_ego = T_ego_from_lidar @ T_lidar0_from_lidar @ inv(T_ego_from_lidar)`; the first ego pose is assumed
level. Each rig pose then keeps x, y and yaw of its ego_pose and takes z (added to the first ego pose's z), roll and
pitch (ZYX Euler angles) from the odometry interpolated at its time.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from drivepose import odometry
from drivepose.errors import DriveposeError, OptimizerDivergedError
from drivepose.geometry import se3
from drivepose.geometry.interpolation import interpolate_poses

from ..common import read_scan


def kiss_icp_version() -> str | None:
    return odometry.kiss_icp_version()


def lidar_odometry(paths: Sequence[Path], max_range_m: float, min_range_m: float, voxel_size_m: float | None,
                   progress, timestamps_ns: np.ndarray | None = None) -> np.ndarray:
    """(N, 4, 4) `T_lidar0_from_lidar` of each scan (nuScenes `.pcd.bin`, N x 5 float32) by KISS-ICP
    (`drivepose.odometry.kiss_icp_odometry`, deskewing off: the sweeps are motion compensated)."""
    odometry.require_kiss_icp("--recover-z kiss-icp", "nuscenes adapter: recover_z",
                              "or convert without --recover-z")
    scans = (read_scan(Path(path), 5, "LIDAR_TOP scan")[:, :3] for path in paths)  # read one at a time
    t = np.arange(len(paths), dtype=np.int64) if timestamps_ns is None else timestamps_ns
    try:
        return odometry.kiss_icp_odometry(
            scans, t, None, max_range_m=max_range_m, min_range_m=min_range_m,
            voxel_size_m=voxel_size_m or float(max_range_m) / 100.0, max_threads=min(2, os.cpu_count() or 1),
            progress=progress, description="KISS-ICP odometry (LIDAR_TOP)", where="nuscenes --recover-z kiss-icp")
    except OptimizerDivergedError as e:
        raise DriveposeError(e.what, e.where, "convert without --recover-z") from None


def recover_z(T_world_from_rig: np.ndarray, rig_ns: np.ndarray, lidar_paths: Sequence[Path], lidar_ns: np.ndarray,
              T_ego_from_lidar: np.ndarray, config, progress) -> tuple[np.ndarray, dict[str, Any]]:
    """The rig poses with z, roll and pitch from odometry; plus a record for the scene metadata."""
    if len(lidar_paths) < 2:
        raise DriveposeError(f"--recover-z needs at least 2 LIDAR_TOP scans, the scene has {len(lidar_paths)}",
                             "nuscenes --recover-z kiss-icp", "convert more frames, or leave --recover-z out")
    T_lidar0 = lidar_odometry(lidar_paths, config.kiss_icp_max_range_m, config.kiss_icp_min_range_m,
                              config.kiss_icp_voxel_size_m, progress, np.asarray(lidar_ns, dtype=np.int64))
    E = np.asarray(T_ego_from_lidar, dtype=np.float64)
    T_ego0_from_ego = se3.orthonormalize(E @ T_lidar0 @ se3.inverse(E))
    odo = interpolate_poses(lidar_ns, T_ego0_from_ego, rig_ns, outside="clamp", where="KISS-ICP odometry")
    ypr_odo = Rotation.from_matrix(odo[:, :3, :3]).as_euler("ZYX")
    ypr_ego = Rotation.from_matrix(np.asarray(T_world_from_rig)[:, :3, :3]).as_euler("ZYX")
    R = Rotation.from_euler("ZYX", np.c_[ypr_ego[:, 0], ypr_odo[:, 1], ypr_odo[:, 2]]).as_matrix()
    t = np.array(T_world_from_rig[:, :3, 3], dtype=np.float64)
    z0 = float(T_world_from_rig[0, 2, 3])
    t[:, 2] = z0 + odo[:, 2, 3]
    out = se3.make(R, t)
    # how well the odometry agrees with the ego poses in the plane (a sanity check, recorded)
    inside = (lidar_ns >= rig_ns[0]) & (lidar_ns <= rig_ns[-1])
    ego_at_lidar = interpolate_poses(rig_ns, T_world_from_rig, lidar_ns, outside="clamp", where="ego poses")
    k0 = int(np.argmax(inside)) if inside.any() else 0
    predicted = ego_at_lidar[k0] @ se3.inverse(T_ego0_from_ego[k0]) @ T_ego0_from_ego
    xy = np.linalg.norm(predicted[inside, :2, 3] - ego_at_lidar[inside, :2, 3], axis=1) if inside.any() else [0.0]
    info = {
        "method": "kiss-icp",
        "kiss_icp_version": kiss_icp_version(),
        "scans": int(len(lidar_paths)),
        "convention": "x, y, yaw from ego_pose; z (relative to the first sweep, which is assumed level), roll and "
                      "pitch (ZYX Euler) from KISS-ICP LIDAR_TOP odometry interpolated at each rig pose's time",
        "config": {"max_range_m": config.kiss_icp_max_range_m, "min_range_m": config.kiss_icp_min_range_m,
                   "voxel_size_m": config.kiss_icp_voxel_size_m or config.kiss_icp_max_range_m / 100.0,
                   "deskew": False},
        "z_range_m": [float(t[:, 2].min()), float(t[:, 2].max())],
        "max_abs_roll_deg": float(np.degrees(np.abs(ypr_odo[:, 2]).max())),
        "max_abs_pitch_deg": float(np.degrees(np.abs(ypr_odo[:, 1]).max())),
        "odometry_xy_vs_ego_pose_m": {"max": float(np.max(xy)), "rms": float(np.sqrt(np.mean(np.square(xy))))},
    }
    return out, info
