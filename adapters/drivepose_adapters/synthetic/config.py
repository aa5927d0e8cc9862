"""Configuration of the synthetic adapter: one dataclass, three presets.

Fields left at `None` take the preset's value (`resolve`). Imports nothing heavy, so `drivepose plugins list` and
`--help` stay fast. No `from __future__ import annotations` here: the CLI's `--set key=value` coercion reads the
real field types.
"""
import dataclasses
import difflib
from dataclasses import dataclass
from typing import Any, Literal

from drivepose.errors import ConfigError

# Camera layout: name -> (yaw in degrees about the rig's z axis, mounting position in the rig frame, metres).
# Rig frame = vehicle frame: x forward, y left, z up, origin at the rear axle on the ground.
CAMERA_LAYOUT: dict[str, tuple[float, tuple[float, float, float]]] = {
    "cam_front": (0.0, (1.75, 0.0, 1.50)),
    "cam_front_left": (55.0, (1.55, 0.45, 1.50)),
    "cam_front_right": (-55.0, (1.55, -0.45, 1.50)),
    "cam_back_left": (110.0, (0.95, 0.55, 1.50)),
    "cam_back_right": (-110.0, (0.95, -0.55, 1.50)),
    "cam_back": (180.0, (-0.85, 0.0, 1.55)),
}
LIDAR_NAME = "lidar_top"
LIDAR_POSITION = (1.0, 0.0, 1.80)

PRESETS: dict[str, dict[str, Any]] = {
    # A few seconds: tests.
    "tiny": dict(cameras=3, width=96, height=64, frames=16, length_m=10.0, rate_hz=10.0, supersample=3,
                 lidar_beams=16, lidar_azimuth_steps=512, moving_objects=0, subsequence_length_m=4.5),
    # The demo and benchmark scene: cheap enough for a CPU NeRF, two subsequences.
    "default": dict(cameras=3, width=240, height=160, frames=70, length_m=45.0, rate_hz=10.0, supersample=3,
                    lidar_beams=32, lidar_azimuth_steps=1024, moving_objects=2, subsequence_length_m=22.0),
    # Six cameras all around.
    "wide": dict(cameras=6, width=240, height=160, frames=70, length_m=45.0, rate_hz=10.0, supersample=3,
                 lidar_beams=32, lidar_azimuth_steps=1024, moving_objects=2, subsequence_length_m=22.0),
}


@dataclass
class Config:
    """Synthetic street scene. `None` fields take the preset's value (see `PRESETS`)."""

    preset: Literal["tiny", "default", "wide"] = "default"  # tiny: tests; default: demo/benchmark; wide: 6 cameras
    seed: int = 0  # everything (street, drive, rig, perturbation) follows from it
    # --- sensors
    cameras: int | None = None  # 1..6, taken in the order of CAMERA_LAYOUT
    width: int | None = None  # image width in pixels (None: the preset's)
    height: int | None = None  # image height in pixels (None: the preset's)
    hfov_deg: float = 70.0  # horizontal field of view of every camera
    distortion: bool = False  # OpenCV k1, k2, p1, p2, k3 model instead of pinhole
    supersample: int | None = None  # s x s rays per pixel, averaged (anti-aliasing)
    adaptive_supersampling: bool = True  # supersample only pixels at edges and details (about 2x faster)
    shadows: bool = True  # cast shadows from a fixed sun (view-independent)
    lidar_beams: int | None = None  # from lidar_min_elevation_deg to lidar_max_elevation_deg
    lidar_azimuth_steps: int | None = None  # rays per beam and sweep
    lidar_min_elevation_deg: float = -25.0  # elevation of the lowest LiDAR beam
    lidar_max_elevation_deg: float = 15.0  # elevation of the highest LiDAR beam
    lidar_max_range_m: float = 80.0  # no return beyond (nor from the sky)
    lidar_range_noise_m: float = 0.0  # Gaussian sigma on each range
    # --- drive
    frames: int | None = None  # LiDAR sweeps = trajectory samples; cameras get frames - 1 images each
    length_m: float | None = None  # distance driven between the first and the last sweep
    rate_hz: float | None = None  # LiDAR (and camera) rate
    moving_objects: int | None = None  # cars driving along the road (dynamic masks, moving boxes)
    subsequence_length_m: float | None = None  # pieces of the drive (the last, partial piece is dropped)
    # --- perturbation of the `original` pose set (the MOISST benchmark's setting by default)
    extrinsic_rotation_deg: float = 2.0  # exact angle of every non-reference sensor's extrinsic error
    extrinsic_translation_m: float = 0.20  # exact norm of every non-reference sensor's extrinsic error
    trajectory_drift_m: float = 0.10  # maximum norm of a smooth translation drift
    trajectory_rotation_drift_deg: float = 0.0  # maximum angle of a smooth rotation drift
    trajectory_jitter_m: float = 0.02  # Gaussian sigma per axis, per frame
    se2_poses: bool = False  # drop z, roll and pitch of the original trajectory (nuScenes-style ego poses)
    # --- output
    export_mesh: bool = True  # synthetic/mesh.ply, the static scene in world coordinates
    dynamic_mask_margin_m: float = 0.3  # boxes grown by this on every side for masks and point removal
    remove_dynamic_points: bool = True  # drop LiDAR points inside enlarged moving boxes, as every adapter does
    threads: int = 0  # rendering threads; 0 = one per CPU core (at most 4). The output does not depend on it.


def _check(cond: bool, field: str, what: str, fix: str) -> None:
    if not cond:
        raise ConfigError(what, f"synthetic config: {field}", fix)


def resolve(config: Config) -> Config:
    """A copy of `config` with the preset applied to `None` fields, validated."""
    if config.preset not in PRESETS:
        close = difflib.get_close_matches(str(config.preset), PRESETS, n=1)
        raise ConfigError(f"unknown preset {config.preset!r}", "synthetic config: preset",
                          f"use one of {sorted(PRESETS)}" + (f" (did you mean {close[0]!r}?)" if close else ""))
    preset = PRESETS[config.preset]
    values = dataclasses.asdict(config)
    for key, value in preset.items():
        if values.get(key) is None:
            values[key] = value
    c = Config(**values)
    _check(1 <= c.cameras <= len(CAMERA_LAYOUT), "cameras", f"{c.cameras} cameras", f"use 1..{len(CAMERA_LAYOUT)}")
    _check(c.width >= 8 and c.height >= 8, "width/height", f"image size {c.width}x{c.height} is too small",
           "use at least 8x8 pixels")
    _check(c.frames >= 3, "frames", f"{c.frames} frames", "use at least 3 frames")
    _check(c.length_m > 0, "length_m", f"length {c.length_m} m", "use a positive length")
    _check(c.rate_hz > 0, "rate_hz", f"rate {c.rate_hz} Hz", "use a positive rate")
    _check(c.length_m * c.rate_hz / (c.frames - 1) <= 25.0, "length_m/frames",
           f"{c.length_m} m in {c.frames} frames at {c.rate_hz} Hz is faster than 25 m/s",
           "add frames or shorten length_m")
    _check(1 <= c.supersample <= 8, "supersample", f"supersample {c.supersample}", "use 1..8")
    _check(0 < c.hfov_deg < 150, "hfov_deg", f"field of view {c.hfov_deg} deg", "use 0 < hfov_deg < 150")
    _check(c.lidar_beams >= 1 and c.lidar_azimuth_steps >= 8, "lidar_beams/lidar_azimuth_steps",
           f"{c.lidar_beams} beams x {c.lidar_azimuth_steps} steps", "use at least 1 beam and 8 steps")
    _check(c.lidar_min_elevation_deg < c.lidar_max_elevation_deg, "lidar_min_elevation_deg",
           "the minimum elevation is not below the maximum", "swap them")
    _check(c.lidar_max_range_m > 1.0, "lidar_max_range_m", f"{c.lidar_max_range_m} m", "use more than 1 m")
    _check(c.threads >= 0, "threads", f"{c.threads}", "use 0 (automatic) or more")
    _check(c.moving_objects >= 0, "moving_objects", f"{c.moving_objects}", "use 0 or more")
    _check(c.subsequence_length_m > 0, "subsequence_length_m", f"{c.subsequence_length_m}", "use a positive length")
    for name in ("extrinsic_rotation_deg", "extrinsic_translation_m", "trajectory_drift_m",
                 "trajectory_rotation_drift_deg", "trajectory_jitter_m", "lidar_range_noise_m",
                 "dynamic_mask_margin_m"):
        _check(getattr(c, name) >= 0, name, f"{name} = {getattr(c, name)} is negative", "use 0 or more")
    _check(c.extrinsic_rotation_deg < 180, "extrinsic_rotation_deg", "angle >= 180 deg", "use less than 180")
    return c


def scene_name(config: Config) -> str:
    return f"synthetic-{config.preset}-seed{config.seed}"
