"""Tiny hand-made scenes written with `SceneWriter` (no adapter), for format, model and CLI tests.

```python
from scene_helpers import make_scene
path = make_scene(tmp_path / "scene", n_frames=5, cameras=2)
```
The rig (x forward, y left, z up) drives along world x at `speed_mps` with a slight yaw; cameras look forward
(OpenCV axes), the LiDAR sits on the roof. Images are small smooth RGB patterns, scans a few random points.
"""
from __future__ import annotations

import contextlib
import dataclasses
from pathlib import Path
from typing import Iterable

import numpy as np

from drivepose.format import SceneWriter
from drivepose.geometry import se3
from drivepose.model import Boxes, PoseSet, Sensor, Subsequence, Trajectory

EPOCH_NS = 1_600_000_000_000_000_000
DT_NS = 100_000_000  # 10 Hz

# camera axes (x right, y down, z forward) expressed in the rig frame (x forward, y left, z up)
R_RIG_FROM_CAMERA = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def camera_sensor(name: str = "cam_0", width: int = 32, height: int = 24, distortion: dict | None = None) -> Sensor:
    K = np.array([[0.8 * width, 0.0, (width - 1) / 2], [0.0, 0.8 * width, (height - 1) / 2], [0.0, 0.0, 1.0]])
    return Sensor(name, "camera", width, height, K, "opencv" if distortion else "pinhole", distortion)


def lidar_sensor(name: str = "lidar") -> Sensor:
    return Sensor(name, "lidar", point_columns=("x", "y", "z", "intensity"))


def rig_trajectory(n: int, start_ns: int = EPOCH_NS, dt_ns: int = DT_NS, speed_mps: float = 10.0,
                   yaw_rate: float = 0.05, origin=(1000.0, 2000.0, 30.0)) -> Trajectory:
    """`T_world_from_rig` at n samples: forward motion along a gentle curve."""
    t = start_ns + np.arange(n, dtype=np.int64) * dt_ns
    s = (t - start_ns) * 1e-9
    yaw = yaw_rate * s
    R = np.stack([np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]]) for a in yaw])
    # integrate the heading for a consistent path
    step = speed_mps * dt_ns * 1e-9
    p = np.zeros((n, 3))
    for i in range(1, n):
        p[i] = p[i - 1] + step * np.array([np.cos(yaw[i - 1]), np.sin(yaw[i - 1]), 0.0])
    return Trajectory(t, se3.make(R, p + np.asarray(origin)))


def extrinsics(camera_names: Iterable[str], lidar_name: str | None = "lidar") -> dict[str, np.ndarray]:
    out = {}
    for i, name in enumerate(camera_names):
        yaw = np.radians(45.0 * i)  # cameras fan out to the left
        R_yaw = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        out[name] = se3.make(R_yaw @ R_RIG_FROM_CAMERA, [1.5, 0.3 * i, 1.6])
    if lidar_name:
        out[lidar_name] = se3.make(np.eye(3), [0.8, 0.0, 1.9])
    return out


def perturbed(pose_set: PoseSet, name: str, seed: int = 1, angle_deg: float = 0.5, distance_m: float = 0.05,
              reference_fixed: bool = True) -> PoseSet:
    """A copy of `pose_set` with each extrinsic (except the reference's) off by exact amounts."""
    rng = np.random.default_rng(seed)
    ext = {}
    for s, T in pose_set.extrinsics.items():
        if reference_fixed and s == pose_set.reference_sensor:
            ext[s] = T.copy()
        else:
            ext[s] = T @ se3.random_perturbation(rng, angle_deg, distance_m)
    traj = pose_set.trajectory
    return PoseSet(name, pose_set.reference_sensor, ext,
                   Trajectory(traj.timestamps_ns.copy(), traj.T_world_from_x.copy()),
                   metadata={"perturbed_from": pose_set.name, "seed": seed})


def image(width: int, height: int, i: int = 0) -> np.ndarray:
    v, u = np.mgrid[0:height, 0:width]
    rgb = np.stack([u * 255 // max(width - 1, 1), v * 255 // max(height - 1, 1), np.full_like(u, (40 * i) % 256)], -1)
    return rgb.astype(np.uint8)


def make_scene(path: str | Path, n_frames: int = 5, cameras: int = 1, lidar: bool = True, width: int = 32,
               height: int = 24, pose_sets: Iterable[str] = ("original", "ground_truth"), masks: bool = False,
               boxes: Boxes | None = None, subsequences: list[Subsequence] | None = None,
               start_ns: int = EPOCH_NS, dt_ns: int = DT_NS, speed_mps: float = 10.0, points_per_scan: int = 50,
               camera_offset_ns: int = 5_000_000, distortion: dict | None = None, overwrite: bool = False,
               sensor_fields: dict[str, dict] | None = None, sizes: dict[str, tuple[int, int]] | None = None) -> Path:
    """Write a tiny scene at `path` and return it.

    Sensors: `cam_0 .. cam_{cameras-1}` (camera frames `camera_offset_ns` after the LiDAR's) and `lidar` (the
    reference sensor; without LiDAR, `cam_0` is). The rig trajectory has a sample every `dt_ns / 2` and covers all
    frames. Pose sets: `original` with the nominal extrinsics, `ground_truth` = original (the tiny scene is its own
    truth), any other name = original with perturbed extrinsics (seeded by its position). `sensor_fields` sets
    more `Sensor` fields by sensor name (`{"cam_0": {"readout_ns": 30_000_000}}`); `sizes` gives a camera its own
    (width, height).
    """
    path = Path(path)
    cams = [camera_sensor(f"cam_{i}", *(sizes or {}).get(f"cam_{i}", (width, height)), distortion)
            for i in range(cameras)]
    sensors: list[Sensor] = [*cams, *([lidar_sensor()] if lidar else [])]
    sensors = [dataclasses.replace(s, **(sensor_fields or {}).get(s.name, {})) for s in sensors]
    cams = sensors[:cameras]
    reference = "lidar" if lidar else "cam_0"
    frame_t = start_ns + np.arange(n_frames, dtype=np.int64) * dt_ns
    traj = rig_trajectory(2 * n_frames + 1, start_ns, dt_ns // 2, speed_mps)
    base = PoseSet("original", reference, extrinsics([c.name for c in cams], "lidar" if lidar else None), traj,
                   metadata={"source": "scene_helpers"})
    rng = np.random.default_rng(0)
    with SceneWriter(path, name=path.name, reference_sensor=reference, overwrite=overwrite,
                     source={"adapter": "scene_helpers"}) as w:
        for cam in cams:
            w.add_sensor(cam, frame_t + camera_offset_ns)
            for i in range(n_frames):
                w.write_image(cam.name, i, image(cam.width, cam.height, i))
                if masks:
                    m = np.zeros((cam.height, cam.width), bool)
                    m[: cam.height // 4, : cam.width // 4] = True
                    w.write_mask(cam.name, i, m)
        if lidar:
            w.add_sensor(sensors[-1], frame_t)
            for i in range(n_frames):
                pts = np.c_[rng.uniform(-20, 20, (points_per_scan, 3)), rng.uniform(0, 1, (points_per_scan, 1))]
                w.write_points("lidar", i, pts)
        for k, name in enumerate(pose_sets):
            if name == "original":
                w.add_pose_set(base)
            elif name == "ground_truth":
                w.add_pose_set(base.copy("ground_truth"))
            else:
                w.add_pose_set(perturbed(base, name, seed=k))
        if boxes is not None:
            w.set_boxes(boxes)
        if subsequences is not None:
            w.set_subsequences(subsequences)
    return path


# --- resume tests ---------------------------------------------------------------------------------------------
class Interrupt(Exception):
    """Raised by `InterruptingProgress`: stands for a Ctrl-C in the middle of a run."""


class InterruptingProgress:
    """A progress sink that raises `Interrupt` after `after` progress advances (optimizers advance every
    `log_every` iterations), to test that a rerun resumes from the checkpoints."""

    def __init__(self, after: int):
        self.after, self.count = after, 0

    @contextlib.contextmanager
    def task(self, description, total=None):
        outer = self

        class _Task:
            def advance(self, n=1, **fields):
                outer.count += 1
                if outer.count > outer.after:
                    raise Interrupt()

            def update(self, **fields):
                pass

        yield _Task()

    def log(self, message: str) -> None:
        pass


# --- short real runs ------------------------------------------------------------------------------------------
# The paper's joint optimisation: the field stages alone, without MOISST's (and SOAC's) default photometric stages
# and acceptance test, for the tests of the field stages (test_photometric.py tests the rest).
FIELD_ONLY_SCHEDULE = dict(photometric__enabled=False, refine__enabled=False, schedule__pose_warmup=0.2,
                           acceptance__enabled=False)
# The default schedule (photometric alignment, stage 1, stage 2, refinement) at a few iterations of everything.
SHORT_DEFAULT_SCHEDULE = dict(calibration__camera_rays=128, calibration__lidar_rays=64, trajectory__camera_rays=64,
                              trajectory__lidar_rays=128, sampling__camera_samples=6, sampling__lidar_surface_samples=4,
                              sampling__lidar_free_samples=2, field__cell_sizes_m=[1.6], field__plane_channels=4,
                              field__hidden=16, calibration__iterations=6, trajectory__iterations=4,
                              trajectory__iterations_cold=4, execution__log_every=2, device="cpu",
                              photometric__enabled=True, refine__enabled=True, photometric__iterations=4,
                              photometric__blur_px=[2.0], refine__blur_px=[1.0], photometric__points=3000)
# A tiny configuration of the two-stage optimizers: stage 1 alone, the paper's field-only schedule.
TINY_CALIBRATION = dict(stage="calibration", device="cpu", calibration__iterations=300, calibration__camera_rays=1024,
                        calibration__lidar_rays=512, sampling__camera_samples=16, execution__subsequence_workers=1,
                        **FIELD_ONLY_SCHEDULE)


def tiny_calibration_run(optimizer_class, scene):
    """Run `optimizer_class` (moisst, soac) with `TINY_CALIBRATION` from the scene's `original` pose set on its
    subsequences. Returns (result, (rotation before, after), (translation before, after)): the medians over the
    scene's cameras of the extrinsic error against `ground_truth` (deg, m)."""
    from drivepose.progress import NullProgress

    init, gt = scene.pose_set("original"), scene.pose_set("ground_truth")
    result = optimizer_class(configured(optimizer_class.Config, **TINY_CALIBRATION)).run(
        scene, init, scene.subsequences(), None, NullProgress())
    before = np.array([se3.relative_error(init.extrinsics[s], gt.extrinsics[s]) for s in scene.cameras()])
    after = np.array([se3.relative_error(result.pose_set.extrinsics[s], gt.extrinsics[s]) for s in scene.cameras()])
    return (result, (float(np.median(before[:, 0])), float(np.median(after[:, 0]))),
            (float(np.median(before[:, 1])), float(np.median(after[:, 1]))))


def configured(config_class, **settings):
    """An instance of `config_class` with `settings` in its sections: `section__key=value` stands for the dotted
    key `section.key` (`configured(MoisstOptimizer.Config, calibration__iterations=30, device="cpu")`)."""
    from drivepose.config import build_config, unflatten

    return build_config(config_class, unflatten({k.replace("__", "."): v for k, v in settings.items()}))
