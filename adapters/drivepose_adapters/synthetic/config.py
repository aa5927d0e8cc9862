"""Configuration of the synthetic adapter: one dataclass and its presets (the generic street rig in `tiny`,
`default` and `wide`; the four datasets' rigs in `kitti360`, `nuscenes`, `pandaset`, `waymo` and their `-tiny`
variants).

Fields left at `None` take the preset's value (`resolve`). Imports nothing heavy, so `drivepose plugins list` and
`--help` stay fast. No `from __future__ import annotations` here: the CLI's `--set key=value` coercion reads the
real field types.
"""
import dataclasses
import difflib
from dataclasses import dataclass, field
from typing import Any, Literal

from drivepose.errors import ConfigError
from drivepose.temporal import READOUT_DIRECTIONS

from .rigs import CAMERA_LAYOUT, DATASET_RIGS

DATASETS = tuple(DATASET_RIGS)  # kitti360, nuscenes, pandaset, waymo
# Extrinsic error of the `original` pose set: a good factory calibration, or a broken one.
CALIBRATION_ERRORS = {"factory": (0.5, 0.05), "broken": (2.0, 0.20)}  # (degrees, metres)

# Every time switch off (`Timing` documents each): the value of every preset.
TIMING_OFF = dict(camera_time_offset_ms=0.0, rolling_shutter_ms=0.0, rolling_shutter_direction="top_to_bottom",
                  lidar_spin=False, lidar_point_times="azimuth")

# The time effects of each dataset that its adapter models (docs/adapters.md, "Time"), on in its presets:
# KITTI-360 publishes raw Velodyne sweeps (not motion-compensated); Waymo's cameras have a horizontal rolling
# shutter (the devkit's camera-model test: FRONT reads out LEFT_TO_RIGHT, 50 ms from trigger to readout done).
# nuScenes and PandaSet sweeps come motion-compensated, and their cameras are taken as global-shutter.
DATASET_TIMING: dict[str, dict[str, Any]] = {
    "kitti360": dict(lidar_spin=True),
    "waymo": dict(rolling_shutter_ms=50.0, rolling_shutter_direction="left_to_right"),
}

# The datasets whose adapter promises synchronised timestamps (scene metadata `time_synchronised`): KITTI-360's
# Velodyne triggers its cameras, and its adapter times every sensor of a frame at the Velodyne's stamp. Their
# presets promise it too (without `camera_time_offset_ms`), so a rehearsal runs what a user of that dataset gets.
SYNCHRONISED_DATASETS = ("kitti360",)

_GENERIC = dict(width=240, height=160, hfov_deg=70.0, rate_hz=10.0, supersample=3, lidar_beams=32,
                lidar_azimuth_steps=1024, lidar_min_elevation_deg=-25.0, lidar_max_elevation_deg=15.0,
                lidar_max_range_m=80.0, lidar_range_noise_m=0.0, calibration_error="broken",
                trajectory_rotation_drift_deg=0.0, se2_poses=False, pedestrians=0, image_scale=1.0, realism={},
                timing=TIMING_OFF)

# Every sensor-realism switch on (the dataset-shaped presets); `Realism` documents each.
ALL_REALISM = dict(lidar_dropouts=True, exposure_changes=True, vignetting=True, sensor_noise=True, motion_blur=True,
                   specular=True, box_errors=True)


def _dataset_preset(dataset: str, *, length_m: float, frames: int, subsequence_length_m: float,
                    tiny: bool) -> dict[str, Any]:
    """A drive shaped like `dataset`: its rig, rates and pose errors, realism on; `tiny` shrinks images and the
    drive for tests (same rig, same effects)."""
    lidar = DATASET_RIGS[dataset].lidar
    values = dict(
        _GENERIC, dataset=dataset, cameras=len(DATASET_RIGS[dataset].cameras), width=None, height=None,
        hfov_deg=None, rate_hz=lidar.rate_hz, supersample=2, lidar_beams=lidar.beams,
        lidar_azimuth_steps=lidar.azimuth_steps, lidar_min_elevation_deg=lidar.min_elevation_deg,
        lidar_max_elevation_deg=lidar.max_elevation_deg, lidar_max_range_m=lidar.max_range_m,
        lidar_range_noise_m=lidar.range_noise_m, frames=frames, length_m=length_m, moving_objects=3, pedestrians=4,
        subsequence_length_m=subsequence_length_m, calibration_error="factory",
        # nuScenes ego poses are planar (z, roll and pitch dropped); the others drift in 6-DoF with jitter
        se2_poses=dataset == "nuscenes", trajectory_rotation_drift_deg=0.0 if dataset == "nuscenes" else 0.1,
        realism=dict(ALL_REALISM),
        # PandaSet gives every point its time in a column; the spinning LiDARs of the others imply it by azimuth
        timing=dict(TIMING_OFF, lidar_point_times="time_offset_s" if dataset == "pandaset" else "azimuth",
                    **DATASET_TIMING.get(dataset, {})))
    if tiny:
        values.update(image_scale=0.1, supersample=1, lidar_azimuth_steps=max(256, lidar.azimuth_steps // 4),
                      frames=max(8, round(frames * 12.0 / length_m)), length_m=12.0, subsequence_length_m=5.0,
                      moving_objects=1, pedestrians=2)
    return values


PRESETS: dict[str, dict[str, Any]] = {
    # A few seconds: tests.
    "tiny": dict(_GENERIC, cameras=3, width=96, height=64, frames=16, length_m=10.0, supersample=3,
                 lidar_beams=16, lidar_azimuth_steps=512, moving_objects=0, subsequence_length_m=4.5),
    # The demo and benchmark scene: cheap enough for a CPU NeRF, two subsequences.
    "default": dict(_GENERIC, cameras=3, frames=70, length_m=45.0, moving_objects=2, subsequence_length_m=22.0),
    # Six cameras all around.
    "wide": dict(_GENERIC, cameras=6, frames=70, length_m=45.0, moving_objects=2, subsequence_length_m=22.0),
}
# The paper's subsequences: 3 x 50 m (KITTI-360, Waymo), 3 x 30 m (nuScenes), the whole ~80 m drive (PandaSet),
# at each dataset's typical urban speed (7.5, 5, 10, 7.5 m/s) and LiDAR rate.
_DRIVES = {"kitti360": (155.0, 208, 50.0), "nuscenes": (95.0, 381, 30.0), "pandaset": (80.0, 80, 78.0),
           "waymo": (155.0, 208, 50.0)}
for _name, (_length, _frames, _sub) in _DRIVES.items():
    PRESETS[_name] = _dataset_preset(_name, length_m=_length, frames=_frames, subsequence_length_m=_sub, tiny=False)
    PRESETS[f"{_name}-tiny"] = _dataset_preset(_name, length_m=_length, frames=_frames, subsequence_length_m=_sub,
                                               tiny=True)
PresetName = Literal["tiny", "default", "wide", "kitti360", "nuscenes", "pandaset", "waymo", "kitti360-tiny",
                     "nuscenes-tiny", "pandaset-tiny", "waymo-tiny"]


@dataclass
class Realism:
    """Sensor effects of real data, each a switch; `None` takes the preset's value (all on in the dataset-shaped
    presets, all off in tiny/default/wide)."""

    lidar_dropouts: bool | None = None  # weak returns (reflectivity * cos / range^2) lost, and 1 % random misses
    exposure_changes: bool | None = None  # per-camera auto-exposure gain 0.75-1.3 and white balance +-4 %, smooth
    vignetting: bool | None = None  # brightness falling off as cos(off-axis angle): 20-40 % at wide-lens corners
    sensor_noise: bool | None = None  # shot and read noise on every pixel: sigma 1.5 % of full scale in mid-grey
    motion_blur: bool | None = None  # blur along the image motion of the static scene during exposure_time_ms
    exposure_time_ms: float = 4.0  # shutter time for the motion blur (daylight; 0: no blur)
    specular: bool | None = None  # paint and glass (cars, facades, shops) mirror the sky and sun: view-dependent
    box_errors: bool | None = None  # boxes off by 5-10 cm, 3-5 %, 1-2 deg, 2 cm jitter: imperfect masks


LIDAR_POINT_TIMES = ("azimuth", "time_offset_s")
ReadoutDirection = Literal["top_to_bottom", "bottom_to_top", "left_to_right", "right_to_left"]


@dataclass
class Timing:
    """When each pixel and LiDAR point is captured (`timing.py`), each a switch; `None` takes the preset's value
    (off in the generic presets; the dataset-shaped ones have their dataset's, `DATASET_TIMING`)."""

    camera_time_offset_ms: float | None = None  # each camera's unknown time offset, uniform in +-this (0: none)
    rolling_shutter_ms: float | None = None  # camera readout, line by line, each at its own time (0: global)
    rolling_shutter_direction: ReadoutDirection | None = None  # the order of the lines (rows or columns)
    lidar_spin: bool | None = None  # sweeps not motion-compensated: each point measured at its azimuth's time
    # how a spinning sweep gives its points' times: by their azimuth, or in a `time_offset_s` column
    lidar_point_times: Literal["azimuth", "time_offset_s"] | None = None

    @property
    def enabled(self) -> bool:
        """Whether any switch is on (a resolved `Timing`)."""
        return self.camera_time_offset_ms > 0 or self.rolling_shutter_ms > 0 or bool(self.lidar_spin)


@dataclass
class Config:
    """Synthetic street scene. `None` fields take the preset's value (see `PRESETS`)."""

    # tiny: tests; default: demo/benchmark; wide: 6 cameras; kitti360/nuscenes/pandaset/waymo: drives shaped like
    # those datasets at native image size, realism on; <dataset>-tiny: the same rig and effects, small, for tests
    preset: PresetName = "default"
    seed: int = 0  # everything (street, drive, rig, perturbation) follows from it
    # --- sensors
    cameras: int | None = None  # how many of the rig's cameras, in the rig's order
    width: int | None = None  # image width of every camera in pixels (None: the preset's, or each camera's native)
    height: int | None = None  # image height of every camera in pixels (None: as width)
    image_scale: float | None = None  # dataset rigs: native image sizes times this (0.5: half size)
    hfov_deg: float | None = None  # horizontal field of view of every camera (None: the preset's or the rig's)
    distortion: bool = False  # OpenCV k1, k2, p1, p2, k3 model instead of pinhole
    # kitti360 rigs: add the side fisheyes image_02 / image_03 (`mei` model, 1400x1400 x image_scale) after the
    # perspective cameras; off by default, so the presets' content does not change
    fisheyes: bool = False
    supersample: int | None = None  # s x s rays per pixel, averaged (anti-aliasing)
    adaptive_supersampling: bool = True  # supersample only pixels at edges and details (about 2x faster)
    shadows: bool = True  # cast shadows from a fixed sun (view-independent)
    lidar_beams: int | None = None  # from lidar_min_elevation_deg to lidar_max_elevation_deg
    lidar_azimuth_steps: int | None = None  # rays per beam and sweep
    lidar_min_elevation_deg: float | None = None  # elevation of the lowest LiDAR beam
    lidar_max_elevation_deg: float | None = None  # elevation of the highest LiDAR beam
    lidar_max_range_m: float | None = None  # no return beyond (nor from the sky)
    lidar_range_noise_m: float | None = None  # Gaussian sigma on each range
    realism: Realism = field(default_factory=Realism)  # sensor effects of real data
    timing: Timing = field(default_factory=Timing)  # time offsets, rolling shutters, un-deskewed LiDAR sweeps
    # --- drive
    frames: int | None = None  # LiDAR sweeps = trajectory samples
    length_m: float | None = None  # distance driven between the first and the last sweep
    rate_hz: float | None = None  # LiDAR rate (the generic rig's cameras fire after every sweep)
    moving_objects: int | None = None  # cars driving along the road (dynamic masks, moving boxes)
    pedestrians: int | None = None  # people walking along the pavements (dynamic masks, moving boxes)
    subsequence_length_m: float | None = None  # pieces of the drive (the last, partial piece is dropped)
    # --- perturbation of the `original` pose set
    calibration_error: Literal["factory", "broken"] | None = None  # extrinsic error 0.5 deg / 5 cm or 2 deg / 20 cm
    extrinsic_rotation_deg: float | None = None  # exact angle of every non-reference sensor's extrinsic error
    extrinsic_translation_m: float | None = None  # exact norm of every non-reference sensor's extrinsic error
    trajectory_drift_m: float = 0.10  # maximum norm of a smooth translation drift
    trajectory_rotation_drift_deg: float | None = None  # maximum angle of a smooth rotation drift
    trajectory_jitter_m: float = 0.02  # Gaussian sigma per axis, per frame
    se2_poses: bool | None = None  # drop z, roll and pitch of the original trajectory (nuScenes-style ego poses)
    # --- output
    export_mesh: bool = True  # synthetic/mesh.ply, the static scene in world coordinates
    dynamic_mask_margin_m: float = 0.3  # boxes grown by this on every side for masks and point removal
    remove_dynamic_points: bool = True  # drop LiDAR points inside enlarged moving boxes, as every adapter does
    threads: int = 0  # rendering threads; 0 = one per CPU core (at most 4). The output does not depend on it.

    @property
    def dataset(self) -> str | None:
        """The dataset whose rig this scene reproduces (None: the generic street rig)."""
        return PRESETS.get(self.preset, {}).get("dataset")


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
    values = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    for key, value in preset.items():
        if key in values and values[key] is None:
            values[key] = value
    realism = {f.name: getattr(config.realism, f.name) for f in dataclasses.fields(Realism)}
    for key in realism:
        if realism[key] is None:
            realism[key] = preset["realism"].get(key, False)
    values["realism"] = Realism(**realism)
    timing = {f.name: getattr(config.timing, f.name) for f in dataclasses.fields(Timing)}
    values["timing"] = Timing(**{k: preset["timing"][k] if v is None else v for k, v in timing.items()})
    level = CALIBRATION_ERRORS.get(values["calibration_error"])
    _check(level is not None, "calibration_error", f"calibration error {values['calibration_error']!r}",
           f"use one of {sorted(CALIBRATION_ERRORS)}")
    if values["extrinsic_rotation_deg"] is None:
        values["extrinsic_rotation_deg"] = level[0]
    if values["extrinsic_translation_m"] is None:
        values["extrinsic_translation_m"] = level[1]
    c = Config(**values)
    rig_cameras = len(DATASET_RIGS[c.dataset].cameras) if c.dataset else len(CAMERA_LAYOUT)
    _check(1 <= c.cameras <= rig_cameras, "cameras", f"{c.cameras} cameras", f"use 1..{rig_cameras}")
    _check(not c.fisheyes or c.dataset == "kitti360", "fisheyes", f"preset {c.preset!r} has no fisheyes",
           "use the kitti360 or kitti360-tiny preset, or leave fisheyes off")
    if c.dataset is None:
        _check(c.width is not None and c.height is not None and c.hfov_deg is not None, "width/height",
               "the generic rig needs an image size and a field of view", "set width, height and hfov_deg")
    _check((c.width is None) == (c.height is None), "width/height", "only one of width and height is set",
           "set both, or neither (each camera's native size times image_scale)")
    _check(c.width is None or (c.width >= 8 and c.height >= 8), "width/height",
           f"image size {c.width}x{c.height} is too small", "use at least 8x8 pixels")
    _check(0 < c.image_scale <= 4, "image_scale", f"image scale {c.image_scale}", "use 0 < image_scale <= 4")
    _check(c.frames >= 3, "frames", f"{c.frames} frames", "use at least 3 frames")
    _check(c.length_m > 0, "length_m", f"length {c.length_m} m", "use a positive length")
    _check(c.rate_hz > 0, "rate_hz", f"rate {c.rate_hz} Hz", "use a positive rate")
    _check(c.length_m * c.rate_hz / (c.frames - 1) <= 25.0, "length_m/frames",
           f"{c.length_m} m in {c.frames} frames at {c.rate_hz} Hz is faster than 25 m/s",
           "add frames or shorten length_m")
    _check(1 <= c.supersample <= 8, "supersample", f"supersample {c.supersample}", "use 1..8")
    _check(c.hfov_deg is None or 0 < c.hfov_deg < 150, "hfov_deg", f"field of view {c.hfov_deg} deg",
           "use 0 < hfov_deg < 150")
    _check(c.lidar_beams >= 1 and c.lidar_azimuth_steps >= 8, "lidar_beams/lidar_azimuth_steps",
           f"{c.lidar_beams} beams x {c.lidar_azimuth_steps} steps", "use at least 1 beam and 8 steps")
    _check(c.lidar_min_elevation_deg < c.lidar_max_elevation_deg, "lidar_min_elevation_deg",
           "the minimum elevation is not below the maximum", "swap them")
    _check(c.lidar_max_range_m > 1.0, "lidar_max_range_m", f"{c.lidar_max_range_m} m", "use more than 1 m")
    _check(c.threads >= 0, "threads", f"{c.threads}", "use 0 (automatic) or more")
    _check(c.moving_objects >= 0, "moving_objects", f"{c.moving_objects}", "use 0 or more")
    _check(c.pedestrians >= 0, "pedestrians", f"{c.pedestrians}", "use 0 or more")
    _check(c.subsequence_length_m > 0, "subsequence_length_m", f"{c.subsequence_length_m}", "use a positive length")
    for name in ("extrinsic_rotation_deg", "extrinsic_translation_m", "trajectory_drift_m",
                 "trajectory_rotation_drift_deg", "trajectory_jitter_m", "lidar_range_noise_m",
                 "dynamic_mask_margin_m"):
        _check(getattr(c, name) >= 0, name, f"{name} = {getattr(c, name)} is negative", "use 0 or more")
    _check(c.extrinsic_rotation_deg < 180, "extrinsic_rotation_deg", "angle >= 180 deg", "use less than 180")
    _check(c.realism.exposure_time_ms >= 0, "realism.exposure_time_ms", f"{c.realism.exposure_time_ms} ms",
           "use 0 or more")
    for name in ("camera_time_offset_ms", "rolling_shutter_ms"):  # within 1 s, as the time offsets of a pose set
        value = getattr(c.timing, name)
        _check(0 <= value < 1000, f"timing.{name}", f"{value} ms", "use 0 (off) up to less than 1000 ms")
    _check(c.timing.rolling_shutter_direction in READOUT_DIRECTIONS, "timing.rolling_shutter_direction",
           f"{c.timing.rolling_shutter_direction!r}", f"use one of {', '.join(READOUT_DIRECTIONS)}")
    _check(c.timing.lidar_point_times in LIDAR_POINT_TIMES, "timing.lidar_point_times",
           f"{c.timing.lidar_point_times!r}", f"use one of {', '.join(LIDAR_POINT_TIMES)}")
    return c


def scene_name(config: Config) -> str:
    return f"synthetic-{config.preset}-seed{config.seed}"
