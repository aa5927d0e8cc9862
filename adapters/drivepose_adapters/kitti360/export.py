"""A pose set -> KITTI-360's own pose and calibration files (the inverse of the adapter's conversion).

Written under `out` in the dataset's layout (and nothing else; overlay them on a copy of the dataset):
```
data_poses/{seq}/poses.txt             frame id + 3x4 IMU/GPS -> world, one line per frame of the scene
data_poses/{seq}/cam0_to_world.txt     frame id + 4x4 rectified image_00 -> world
calibration/calib_cam_to_pose.txt      image_0k: 3x4 camera -> IMU/GPS (unrectified: T_rig_from_image_0k @ R_rect_0k)
calibration/calib_cam_to_velo.txt      3x4 unrectified image_00 -> Velodyne
```
Cameras the scene does not hold (the fisheyes, an unselected perspective camera) keep the dataset's values,
recorded in the scene at conversion. Numbers are written with `repr`, so converting the written files again gives
the same pose set to the last bit of float64 (up to the orthonormalisation of rotations, ~1e-16).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from drivepose.atomic import write_text
from drivepose.errors import DriveposeError
from drivepose.geometry import se3
from drivepose.model import PoseSet

LIDAR = "velodyne"
SIDECAR = "kitti360/frames.npz"


def _num(x: float) -> str:
    return repr(float(x))


def _row(values: np.ndarray) -> str:
    return " ".join(_num(v) for v in np.asarray(values, dtype=np.float64).ravel())


def _from_3x4(rows) -> np.ndarray:
    T = np.eye(4)
    T[:3] = np.asarray(rows, dtype=np.float64).reshape(3, 4)
    return T


def _rect(R) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64)
    return T


def export_pose_set(scene, pose_set: PoseSet, out: Path, progress) -> Path:
    meta = scene.metadata.get("kitti360")
    if not isinstance(meta, dict) or "calibration" not in meta:
        raise DriveposeError("the scene has no KITTI-360 metadata", str(scene.path / "scene.json"),
                             "export scenes converted by `drivepose convert kitti360`")
    sequence = meta["sequence"]
    sidecar = scene.path / SIDECAR
    if not sidecar.is_file():
        raise DriveposeError("the KITTI-360 frame ids of the scene are missing", str(sidecar), "reconvert the scene")
    with np.load(sidecar) as z:
        frame_ids = z["frame_ids"].astype(np.int64)
    t = scene.frames(LIDAR).timestamps_ns
    if len(t) != len(frame_ids):
        raise DriveposeError(f"{len(frame_ids)} frame ids for {len(t)} frames", str(sidecar), "reconvert the scene")
    calib = meta["calibration"]
    cam_to_pose = {k: _from_3x4(v) for k, v in calib["calib_cam_to_pose"].items()}
    R_rect = {k: _rect(v) for k, v in calib.get("R_rect", {}).items()}

    with progress.task("writing KITTI-360 poses and calibration", total=4) as task:
        T_world_from_rig = pose_set.T_world_from_rig(t)
        lines = [f"{int(f)} {_row(T[:3])}" for f, T in zip(frame_ids, T_world_from_rig)]
        poses_dir = out / "data_poses" / sequence
        write_text(poses_dir / "poses.txt", "\n".join(lines) + "\n")
        task.advance(1)

        # the (unrectified) camera -> pose calibration of every camera of the original file
        new_cam_to_pose = {}
        for cam, T in cam_to_pose.items():
            if cam in scene.sensors:
                if cam not in R_rect:
                    raise DriveposeError(f"no R_rect for {cam} in the scene metadata", str(scene.path / "scene.json"),
                                         "reconvert the scene")
                new_cam_to_pose[cam] = se3.orthonormalize(pose_set.T_rig_from_sensor(cam) @ R_rect[cam])
            else:
                new_cam_to_pose[cam] = T
        write_text(out / "calibration" / "calib_cam_to_pose.txt",
                   "".join(f"{cam}: {_row(T[:3])}\n" for cam, T in new_cam_to_pose.items()))
        task.advance(1)

        T_velo_from_cam0 = se3.inverse(pose_set.T_rig_from_sensor(LIDAR)) @ new_cam_to_pose["image_00"]
        write_text(out / "calibration" / "calib_cam_to_velo.txt", _row(se3.orthonormalize(T_velo_from_cam0)[:3]) + "\n")
        task.advance(1)

        if "image_00" in scene.sensors:
            T_world_from_cam0 = pose_set.T_world_from_sensor("image_00", t)
        elif "image_00" in R_rect:
            T_world_from_cam0 = T_world_from_rig @ new_cam_to_pose["image_00"] @ se3.inverse(R_rect["image_00"])
        else:
            T_world_from_cam0 = None
            progress.log("kitti360: cam0_to_world.txt not written: R_rect_00 is unknown")
        if T_world_from_cam0 is not None:
            lines = [f"{int(f)} {_row(T)}" for f, T in zip(frame_ids, T_world_from_cam0)]
            write_text(poses_dir / "cam0_to_world.txt", "\n".join(lines) + "\n")
        task.advance(1)
    return out
