"""Sensor rig (ground-truth extrinsics and intrinsics) and the perturbation that makes the `original` pose set."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from drivepose.geometry import se3
from drivepose.model import Sensor, Trajectory

from .config import CAMERA_LAYOUT, LIDAR_NAME, LIDAR_POSITION, Config

# OpenCV camera axes (x right, y down, z forward) of a camera looking along the rig's +x.
R_RIG_FROM_CAMERA_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
CAMERA_PITCH_DOWN_DEG = 3.0
CAMERA_JITTER_NS = 300_000
DISTORTION = {"k1": -0.08, "k2": 0.015, "p1": 0.0008, "p2": -0.0006, "k3": 0.0}


def camera_names(config: Config) -> list[str]:
    return list(CAMERA_LAYOUT)[: config.cameras]


def intrinsics(config: Config) -> np.ndarray:
    f = (config.width / 2) / np.tan(np.radians(config.hfov_deg) / 2)
    return np.array([[f, 0.0, (config.width - 1) / 2], [0.0, f, (config.height - 1) / 2], [0.0, 0.0, 1.0]])


def sensors(config: Config, rng: np.random.Generator) -> list[Sensor]:
    out = [Sensor(LIDAR_NAME, "lidar", point_columns=("x", "y", "z", "intensity"))]
    K = intrinsics(config)
    for name in camera_names(config):
        dist = None
        if config.distortion:
            dist = {k: round(v * float(rng.uniform(0.85, 1.15)), 6) for k, v in DISTORTION.items()}
        out.append(Sensor(name, "camera", config.width, config.height, K.copy(),
                          "opencv" if dist else "pinhole", dist))
    return out


def ground_truth_extrinsics(config: Config, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """`T_rig_from_sensor` of every sensor: nominal mounting plus a small per-seed mounting error (< 1 deg)."""
    def wobble(max_deg):
        axis = rng.normal(size=3)
        return Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(rng.uniform(0, max_deg))).as_matrix()

    T = {LIDAR_NAME: se3.make(wobble(0.8), np.array(LIDAR_POSITION))}
    for name in camera_names(config):
        yaw, position = CAMERA_LAYOUT[name]
        R = Rotation.from_euler("ZY", [yaw, CAMERA_PITCH_DOWN_DEG], degrees=True).as_matrix() @ wobble(0.6)
        T[name] = se3.make(R @ R_RIG_FROM_CAMERA_FORWARD, np.array(position) + rng.uniform(-0.02, 0.02, 3))
    return T


def camera_timestamps(lidar_ns: np.ndarray, config: Config, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Per camera: each sweep's time plus a camera-specific offset of a few ms (and +-0.3 ms jitter); the last
    sweep has no images, so every camera time lies inside the reference trajectory."""
    out = {}
    for i, name in enumerate(camera_names(config)):
        jitter = rng.integers(-CAMERA_JITTER_NS, CAMERA_JITTER_NS + 1, len(lidar_ns) - 1)
        out[name] = lidar_ns[:-1] + camera_offset_ns(i) + jitter
    return out


def camera_offset_ns(index: int) -> int:
    """Nominal delay of camera `index` after each sweep: 2.5 ms, 6.5 ms, 10.5 ms, ..."""
    return int((2.5 + 4.0 * index) * 1e6)


@dataclass
class TrajectoryPerturbation:
    drift_m: np.ndarray  # (N, 3) world-frame translation drift
    rotation_drift_rotvec: np.ndarray  # (N, 3) world-frame rotation drift
    jitter_m: np.ndarray  # (N, 3)
    se2: bool

    def apply(self, trajectory: Trajectory) -> Trajectory:
        T = trajectory.T_world_from_x.copy()
        R_drift = Rotation.from_rotvec(self.rotation_drift_rotvec).as_matrix()
        T[:, :3, :3] = R_drift @ T[:, :3, :3]
        T[:, :3, 3] += self.drift_m + self.jitter_m
        if self.se2:
            yaw = np.arctan2(T[:, 1, 0], T[:, 0, 0])
            T[:, :3, :3] = Rotation.from_euler("Z", yaw[:, None]).as_matrix()
            T[:, 2, 3] = 0.0
        T = se3.orthonormalize(T)
        return Trajectory(trajectory.timestamps_ns.copy(), T, trajectory.where)


def _smooth_curve(rng: np.random.Generator, tau: np.ndarray, magnitude: float, z_scale: float) -> np.ndarray:
    """(N, 3) random low-frequency curve over tau in [0, 1] whose largest norm is exactly `magnitude`."""
    if magnitude == 0:
        return np.zeros((len(tau), 3))
    curve = np.zeros((len(tau), 3))
    for k in range(1, 4):
        amp = rng.normal(size=3) / k
        freq = rng.uniform(0.4, 1.0) * k
        phase = rng.uniform(0, 2 * np.pi, 3)
        curve += amp * np.sin(np.pi * freq * tau[:, None] + phase)
    curve[:, 2] *= z_scale
    return curve * (magnitude / np.linalg.norm(curve, axis=1).max())


def trajectory_perturbation(timestamps_ns: np.ndarray, config: Config,
                            rng: np.random.Generator) -> TrajectoryPerturbation:
    t = timestamps_ns - timestamps_ns[0]
    tau = t / max(t[-1], 1)
    drift = _smooth_curve(rng, tau, config.trajectory_drift_m, z_scale=0.5)
    rot = _smooth_curve(rng, tau, np.radians(config.trajectory_rotation_drift_deg), z_scale=1.0)
    jitter = rng.normal(0.0, config.trajectory_jitter_m, (len(t), 3)) if config.trajectory_jitter_m > 0 else \
        np.zeros((len(t), 3))
    return TrajectoryPerturbation(drift, rot, jitter, config.se2_poses)
