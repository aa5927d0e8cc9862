"""The original pose set of a Waymo context: the vehicle_pose time offset, the rig trajectory and the extrinsics.

- Offset: `vehicle_pose` is timed at key.frame_timestamp_micros + the offset, estimated from the images' own vehicle
  poses (`time_offset`), or forced by `vehicle_pose_time_offset_ms`; 50 ms (half the 100 ms sweep) with a warning
  when the images cannot tell.
- Trajectory (`camera_poses`): 'merged' takes the vehicle_pose samples and each converted image's own vehicle pose
  at its pose_timestamp, one sample per distinct time (vehicle_pose first on a shared time), so every camera frame
  has a rig sample at exactly its time; 'rig' and 'per_image' take the vehicle_pose samples alone.
- Extrinsics: camera_calibration (turned into OpenCV camera axes) and lidar_calibration.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from drivepose.geometry import se3
from drivepose.model import PoseSet, Trajectory

from ..common import merge_pose_samples
from . import time_offset
from .config import Config
from .convert_steps import IMAGE_POSE, T_WAYMO_FROM_OPENCV, Cameras, Frames, ImageRows, Lidars, lidar_sensor_name

DEFAULT_OFFSET_MS = 50.0


def _stats(x: np.ndarray) -> dict[str, float]:
    x = np.atleast_1d(np.asarray(x, dtype=np.float64))
    if len(x) == 0:
        return {"median": 0.0, "max": 0.0}
    return {"median": float(np.median(x)), "max": float(np.max(x))}


def vehicle_pose_offset(c: Config, frames_us: np.ndarray, V: np.ndarray, rows: ImageRows) -> dict[str, Any]:
    """The vehicle pose time offset (`ns`, `ms`), how it was found (`method`: forced, estimated or default) and,
    when estimated, from what and how well; `warning` when the default was assumed."""
    if c.vehicle_pose_time_offset_ms is not None:
        ns = int(round(c.vehicle_pose_time_offset_ms * 1e6))
        return {"ms": ns / 1e6, "ns": ns, "method": "forced"}
    image_ns, image_T = rows.timed_poses()
    est = time_offset.estimate_offset(frames_us * 1000, V[:, :3, 3], image_ns, image_T[:, :3, 3])
    found = {"frames": est.frames, "image_poses": est.images}
    if est.offset_ns is None:
        ns = int(round(DEFAULT_OFFSET_MS * 1e6))
        return {"ms": DEFAULT_OFFSET_MS, "ns": ns, "method": "default", **found,
                "warning": f"not estimated ({est.reason}); assumed {DEFAULT_OFFSET_MS:g} ms, half the 100 ms sweep"}
    return {"ms": est.offset_ns / 1e6, "ns": est.offset_ns, "method": "estimated", **found,
            "residual_cm": est.residual_cm}


def rig_trajectory(c: Config, frames: Frames, cameras: Cameras) -> tuple[Trajectory, dict[str, Any]]:
    """The rig trajectory (module docstring) and its make-up: samples from vehicle_pose and from images, times the
    two shared and, of those, how many disagree."""
    vehicle = frames.vehicle_trajectory
    if c.camera_poses != "merged":
        return vehicle, {"vehicle_pose_samples": len(vehicle), "image_samples": 0, "shared_times": 0,
                         "disagreeing_shared_times": 0}
    parts = [(vehicle.timestamps_ns, vehicle.T_world_from_x)]
    parts += [(cameras.images[n]["ns"], cameras.images[n]["pose"]) for n in cameras.names]
    t, T, part, shared = merge_pose_samples(parts)  # vehicle_pose first on a shared time, then the cameras in order
    info = {"vehicle_pose_samples": int((part == 0).sum()), "image_samples": int((part > 0).sum()), **shared}
    return Trajectory(t, T, where=f"{frames.path} and {cameras.path}: vehicle poses"), info


def original_pose_set(c: Config, ctx: str, frames: Frames, cameras: Cameras, lidars: Lidars,
                      offset: dict[str, Any]) -> tuple[PoseSet, dict[str, Trajectory], dict[str, Any]]:
    """The dataset's poses (rig trajectory, calibration extrinsics), each camera's own image poses and the
    trajectory's make-up."""
    extrinsics = {name: cameras.calib[name]["T_vehicle_from_camera"] @ T_WAYMO_FROM_OPENCV for name in cameras.names}
    for laser in lidars.names:
        extrinsics[lidar_sensor_name(laser)] = lidars.lasers[laser]["E"]
    reference = lidar_sensor_name(lidars.names[0]) if lidars.names else cameras.names[0]
    per_image = {name: Trajectory(cameras.images[name]["ns"], cameras.images[name]["pose"] @ extrinsics[name],
                                  where=f"{cameras.path}: {IMAGE_POSE}") for name in cameras.names}
    trajectory, info = rig_trajectory(c, frames, cameras)
    source = (f"Waymo v2 {ctx}: vehicle_pose at frame time + {offset['ms']:g} ms ({offset['method']})"
              + {"merged": ", merged with each image's own vehicle pose at its pose_timestamp",
                 "per_image": "; per-image camera poses from camera_image", "rig": ""}[c.camera_poses]
              + "; extrinsics from camera_calibration (OpenCV axes) and lidar_calibration")
    original = PoseSet("original", reference, extrinsics, trajectory,
                       per_image if c.camera_poses == "per_image" else {}, metadata={"source": source})
    return original, per_image, info


def image_poses_vs_vehicle_poses(frames: Frames, extrinsics: dict[str, np.ndarray], per_image: dict[str, Trajectory],
                                 cameras: Cameras) -> dict[str, dict[str, Any]]:
    """Per camera, how far the camera poses of the vehicle_pose samples alone (interpolated at each image time
    inside their range) are from the images' own poses (median and max)."""
    vehicle = frames.vehicle_trajectory
    report = {}
    for name in cameras.names:
        ns = cameras.images[name]["ns"]
        inside = (ns >= vehicle.start_ns) & (ns <= vehicle.end_ns)
        rot, trans = se3.relative_error(vehicle.at(ns[inside]) @ extrinsics[name],
                                        per_image[name].T_world_from_x[inside]) if inside.any() else ([], [])
        report[name] = {"frames": int(inside.sum()), "rotation_deg": _stats(rot),
                        "translation_cm": _stats(np.asarray(trans) * 100.0)}
    return report
