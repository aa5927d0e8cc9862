"""Turn per-image poses into a `PoseSet` that breaks the rig, plus the derived extrinsics and their spread.

- Rig trajectory: the init's, unchanged (the reference LiDAR keeps its poses; nerfacto never moves the rig).
- Per camera, `sensor_trajectories[camera]`: one `T_world_from_camera` per frame of that camera. A frame inside a
  subsequence gets its corrected pose (in several overlapping subsequences: the one where the frame is furthest
  from an edge); a frame outside every subsequence keeps its init pose.
- Derived extrinsic: each corrected frame implies T_rig_from_camera_k = inv(T_world_from_rig_init(t_k)) .
  T_world_from_camera_k. The pose set's extrinsic is their mean (rotation: chordal L2 mean,
  `scipy.spatial.transform.Rotation.mean`; translation: arithmetic mean); the spread is the RMS of each frame's
  rotation angle / translation distance to that mean. A rig-consistent method has zero spread.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from drivepose.errors import OptimizerDivergedError
from drivepose.geometry import se3
from drivepose.model import PoseSet, Trajectory


def mean_extrinsic(T_rig_from_camera: np.ndarray) -> tuple[np.ndarray, dict[str, float]]:
    """Mean (4, 4) of per-frame extrinsics (N, 4, 4) and their spread (rotation / translation RMS and max)."""
    T = np.asarray(T_rig_from_camera, dtype=np.float64)
    R_mean = Rotation.from_matrix(T[:, :3, :3]).mean().as_matrix()
    t_mean = T[:, :3, 3].mean(axis=0)
    T_mean = se3.make(R_mean, t_mean)
    rot_deg, trans_m = se3.relative_error(T, np.broadcast_to(T_mean, T.shape))
    d = T[:, :3, 3] - t_mean
    return T_mean, {"frames": int(len(T)),
                    "rotation_std_deg": float(np.sqrt(np.mean(np.square(rot_deg)))),
                    "rotation_max_deg": float(np.max(rot_deg)),
                    "translation_std_cm": float(100 * np.sqrt(np.mean(np.square(trans_m)))),
                    "translation_max_cm": float(100 * np.max(trans_m)),
                    "translation_axis_std_cm": [float(100 * x) for x in d.std(axis=0)]}


def build_pose_set(init: PoseSet, name: str, camera_frames: dict[str, np.ndarray],
                   corrected: dict[str, dict[int, tuple[float, np.ndarray]]], metadata: dict
                   ) -> tuple[PoseSet, dict[str, dict]]:
    """The new pose set and, per camera, its derived extrinsic's spread.

    `corrected[camera][frame index] = (score, T_world_from_camera)`: candidates from each subsequence holding the
    frame; the highest score (distance to the subsequence's nearest edge) wins.
    Raises `OptimizerDivergedError` rather than return a non-finite pose.
    """
    extrinsics = {s: T.copy() for s, T in init.extrinsics.items()}
    sensor_trajectories: dict[str, Trajectory] = {}
    spread: dict[str, dict] = {}
    for cam, frame_ts in camera_frames.items():
        frame_ts = np.asarray(frame_ts, np.int64)
        if not len(frame_ts):
            continue
        T_rig = init.T_world_from_rig(frame_ts, outside="clamp")
        T_cam = init.T_world_from_sensor(cam, frame_ts, outside="clamp")  # frames outside every subsequence
        picks = corrected.get(cam, {})
        idx = np.array(sorted(picks), dtype=np.int64)
        if len(idx):
            T_cam[idx] = np.stack([picks[i][1] for i in idx])
        if not np.isfinite(T_cam).all():
            raise OptimizerDivergedError(f"the corrected pose of a {cam} frame is not finite", "nerfacto output",
                                         "lower pose.lr or the field learning rates")
        sensor_trajectories[cam] = Trajectory(frame_ts.copy(), se3.orthonormalize(T_cam),
                                              where=f"pose set {name}: {cam}")
        if len(idx):
            implied = se3.inverse(T_rig[idx]) @ T_cam[idx]
            T_mean, spread[cam] = mean_extrinsic(implied)
            extrinsics[cam] = se3.orthonormalize(T_mean)
    trajectory = Trajectory(init.trajectory.timestamps_ns.copy(), init.trajectory.T_world_from_x.copy(),
                            where=f"pose set {name}")
    return PoseSet(name, init.reference_sensor, extrinsics, trajectory, sensor_trajectories, metadata), spread
