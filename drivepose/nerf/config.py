"""Configuration of the neural-field machinery, in sections (`--set photometric.blur_px=[2,1]`, YAML sections).

- `FieldFitConfig`: what any fit of a field to a subsequence reads (sampling, field, pose corrections, losses,
  schedules, safety, execution); the NVS metrics subclass it.
- `NerfConfig`: the two-stage optimizers (`moisst`, `soac`): photometric alignment (stage 0), calibration
  (stage 1), trajectory (stage 2), refinement and the held-out acceptance test. Its defaults are the schedule
  measured best on the synthetic ground truth (docs/experiments.md): the cameras' extrinsics come from the
  LiDAR-anchored photometric alignment and stay frozen in the field stage 1 (`schedule.pose_warmup` = 1.0); the
  refinement after stage 2 also moves the trajectory; the result is kept only if it passes the acceptance test.
  The paper's field-only schedule: `photometric.enabled=false refine.enabled=false schedule.pose_warmup=0.2
  acceptance.enabled=false`.

No heavy imports and no `from __future__ import annotations`: the CLI's `--set` coercion reads the real types.
Learning rates of the pose corrections are in *units* (`pose.translation_unit_m`, `pose.rotation_unit_rad`): an
Adam step of lr 0.1 moves an extrinsic by ~0.1 unit.
"""
from dataclasses import dataclass
from dataclasses import field as _field
from typing import ClassVar, Literal

from drivepose.errors import ConfigError


@dataclass
class ImagesConfig:
    """The resolution the camera images are loaded at (`drivepose.downscale`: the paper's per-dataset factors).
    Settings in pixels (blur, borders, strides) count the loaded, downscaled pixels."""

    # images divided by this integer (f x f block mean; a block with a dynamic pixel is dynamic); null = the
    # dataset's default (KITTI-360 2, nuScenes / PandaSet / Waymo 4; SOAC 4 and 6; other scenes 1)
    downscale: int | None = None


@dataclass
class SamplingConfig:
    """Where samples go along camera and LiDAR rays."""

    camera_samples: int = 24  # samples per camera ray, stratified around the LiDAR occupancy hit
    surface_before_m: float = 0.3  # camera samples start this far before the first occupied voxel
    surface_after_m: float = 0.3  # ... and end this far behind the end of that run of occupied voxels
    lidar_surface_samples: int = 12  # LiDAR samples in [range - window, range + window]
    lidar_free_samples: int = 4  # LiDAR samples in the free space [near, range - window]
    lidar_window_m: float = 0.8  # half width of the LiDAR surface window
    near_m: float = 0.3  # no sample closer than this to a ray's origin
    far_m: float = 60.0  # field box: LiDAR points within this horizontal distance of the trajectory
    occupancy_voxel_m: float = 0.2  # LiDAR occupancy grid voxel size
    occupancy_dilation: int = 1  # voxels of dilation (covers initial pose errors of ~ this size)
    lidar_max_points_per_scan: int = 0  # random subset of each scan (0 = all); memory only
    dynamic_margin_m: float = 0.5  # LiDAR points inside moving boxes grown by this margin are dropped


@dataclass
class FieldConfig:
    """The scene field (multi-resolution tri-planes + tiny MLP decoders) and its learning rates."""

    cell_sizes_m: list[float] = _field(default_factory=lambda: [1.6, 0.4, 0.1])  # tri-plane levels, coarse to fine
    plane_channels: int = 8  # feature channels per plane
    plane_combine: Literal["product", "sum"] = "product"  # how a level's three plane samples combine
    max_plane_resolution: int = 1024  # cap of samples per plane axis
    hidden: int = 64  # decoder width
    geo_features: int = 15  # geometry features passed from the density to the colour decoder
    appearance: Literal["embedding", "affine"] = "embedding"  # per-camera appearance: decoder input or colour gain/bias
    appearance_dim: int = 8  # per-camera appearance embedding (appearance = embedding)
    density_bias: float = -1.0  # density = exp(raw + bias)
    grid_lr: float = 0.02  # tri-plane Adam learning rate
    mlp_lr: float = 0.005  # decoders, sky, appearance
    lr_final_ratio: float = 0.3  # field learning rates decay exponentially to this ratio


@dataclass
class PoseConfig:
    """The pose corrections: per-sensor extrinsic `E_cor`, per-subsequence trajectory `T_cor`."""

    translation_unit_m: float = 0.05  # one parameter unit of translation (E_cor and T_cor)
    rotation_unit_rad: float = 0.01  # one parameter unit of E_cor rotation
    trajectory_rotation_unit_rad: float = 0.005  # one parameter unit of T_cor rotation
    trajectory_frequencies: int = 4  # Fourier bands of T_cor's time input (annealed coarse to fine)
    trajectory_hidden: int = 64  # width of T_cor's MLP
    trajectory_layers: int = 2  # hidden layers of T_cor's MLP
    trajectory_residuals: bool = True  # per-sample residuals of T_cor at the rig timestamps (frame jitter)
    extrinsic_lr: float = 0.1  # Adam learning rate of E_cor (units)
    extrinsic_lr_final: float = 0.001  # ... cosine-decayed to this at the end of stage 1
    trajectory_lr: float = 0.002  # Adam learning rate of T_cor's MLP
    trajectory_residual_lr: float = 0.02  # Adam learning rate of T_cor's per-sample residuals (units)
    trajectory_lr_final_ratio: float = 0.01  # T_cor's learning rates decay exponentially to this ratio
    trajectory_prior_weight: float = 1e-3  # L2 on T_cor (units): holds directions the data does not fix
    # Time offsets (drivepose/temporal.py): a dt per camera, calibrated with E_cor in every stage that moves it.
    # auto: on unless the scene promises synchronised timestamps (scene metadata `time_synchronised`); on; off.
    time_offsets: str = "auto"
    time_unit_s: float = 0.005  # one parameter unit of dt: 5 ms move an image like 5 cm at 10 m/s
    time_prior_weight: float = 1e-5  # L2 on dt (units): holds it where the motion says nothing (standing still)
    # Rolling-shutter lines and the points of sweeps that are not motion-compensated at their own times (the
    # scene's `readout_ns` / `motion_compensated`); false takes every frame as one instant (an ablation).
    within_frame_time: bool = True
    # > 0: the points of raw sweeps move with the rig's mean motion over +- this window (s), on the initial
    # trajectory (the occupancy grid, stage 0: `drivepose.temporal.deskew`) and on the corrected one (the field
    # stages, the refinement: `pose.sweep_motion`), rather than with its interpolation between neighbouring frames,
    # which carries their per-frame pose noise into every sweep. 0: the interpolation.
    sweep_motion_window_s: float = 0.0


@dataclass
class LossConfig:
    """Weights of the losses of a field stage."""

    rgb_weight: float = 1.0  # photometric MSE
    depth_weight: float = 0.05  # LiDAR expected-depth L1 (metres)
    line_of_sight_weight: float = 0.1  # URF-style free-space + surface term
    line_of_sight_eps_start_m: float = 0.4  # surface half width of the line-of-sight term, start ...
    line_of_sight_eps_end_m: float = 0.2  # ... and end of each stage (exponential decay)


@dataclass
class ScheduleConfig:
    """Schedules inside a field stage, as fractions of its iterations."""

    geometry_warmup: float = 0.0  # LiDAR rays only (4x as many, no camera rays) until here: density first
    pose_warmup: float = 0.2  # extrinsics frozen until here (geometry + colour warm up first)
    trajectory_start: float = 0.1  # T_cor frozen until here
    pose_ramp: float = 0.05  # pose learning rates ramp up linearly over this fraction
    coarse_to_fine_start: float = 0.2  # finer tri-plane levels ramp in from here ...
    coarse_to_fine_end: float = 0.6  # ... to here (BARF)
    coarse_levels_always_on: int = 1  # levels with weight 1 from the start
    frequency_start: float = 0.1  # T_cor's Fourier bands ramp in from here ...
    frequency_end: float = 0.6  # ... to here
    image_blur_px: float = 0.0  # Gaussian sigma (px) of the photometric targets at the start of a stage (0 = off)
    image_blur_end: float = 0.6  # ... decreasing linearly to sharp images at this fraction of the stage


@dataclass
class SafetyConfig:
    """Divergence detection: a diverged run raises instead of writing poses."""

    divergence_factor: float = 20.0  # loss above this x its best running average = diverged
    max_correction_deg: float = 20.0  # a correction larger than this (or max_correction_m) = diverged
    max_correction_m: float = 2.0  # a correction larger than this (or max_correction_deg) = diverged


@dataclass
class ExecutionConfig:
    """How a run executes, not what it computes: checkpoint keys and result caches leave this section out."""

    checkpoint_every: int = 250  # iterations between checkpoints in the workdir (0 = only at stage ends)
    log_every: int = 10  # iterations between progress updates / record entries
    # the per-subsequence stages (stage 2, and a split stage 1) in this many spawned processes sharing the cores;
    # 0 = auto: on a CPU one per torch thread of this process (so 1 with OMP_NUM_THREADS=1), at most one per
    # subsequence, on CUDA 1; 1 = in this process. The result is the same as in this process with one torch thread.
    subsequence_workers: int = 0


@dataclass
class CalibrationConfig:
    """Stage 1: the field(s) and `E_cor` of the selected subsequences, optimised together."""

    iterations: int = 1500  # stage 1 iterations (all its subsequences together)
    camera_rays: int = 2048  # camera rays per iteration, split over the subsequences of the stage
    lidar_rays: int = 1024  # LiDAR rays per iteration, split likewise
    subsequences: int = 0  # how many subsequences stage 1 optimises together (0 = all), evenly spread
    per_subsequence: bool = False  # one E_cor per subsequence (vehicles differ); the output is the median
    # with nothing coupling the subsequences in stage 1 (E_cor frozen there, or per-subsequence calibration): run it
    # per subsequence (same iterations and rays per subsequence, their own random numbers), each followed by its
    # stage 2, so execution.subsequence_workers can run them side by side; false: one joint stage 1
    split: bool = True
    trajectory_from_cameras: bool = False  # camera rays also move T_cor in stage 1 (else LiDAR only)
    rounds: int = 1  # stage 1 in rounds; each later round re-initialises the fields, keeps the poses
    first_round_fraction: float = 0.4  # share of stage 1's iterations in the first round (the rest split evenly)
    later_pose_warmup: float = 0.6  # later rounds: extrinsics frozen for this fraction of the round (field first)
    later_extrinsic_lr_scale: float = 0.3  # later rounds: pose.extrinsic_lr times this (smaller kicks near the optimum)


@dataclass
class TrajectoryConfig:
    """Stage 2: each subsequence's field and `T_cor` on its own, `E_cor` frozen."""

    iterations: int = 300  # stage 2 iterations per subsequence warm-started from stage 1
    iterations_cold: int = 1500  # stage 2 iterations for a subsequence without a stage 1 warm start
    camera_rays: int = 1024  # camera rays per iteration
    lidar_rays: int = 4096  # LiDAR rays per iteration: scan alignment is what fixes jitter
    warm_start: bool = True  # continue stage 1's field and T_cor where it has them
    edge_blend_s: float = 1.0  # outside every subsequence, the nearest edge's correction fades out over this


@dataclass
class PhotometricConfig:
    """Stage 0: the camera extrinsics aligned to the LiDAR points' colours, no field (drivepose.nerf.photometric)."""

    enabled: bool = True  # run it before stage 1
    solver: Literal["adam", "lbfgs"] = "adam"  # L-BFGS measured worse (docs/experiments.md)
    iterations: int = 400  # solver iterations over all pyramid levels
    blur_px: list[float] = _field(default_factory=lambda: [4.0, 2.0, 1.0, 0.5])  # image pyramid, coarse to fine
    points: int = 30000  # LiDAR points per subsequence
    lr: float = 0.1  # Adam learning rate of E_cor (units)
    # Which LiDAR points and observations the colour comparison trusts (docs/experiments.md, "Stage 0's bias";
    # off by default: on the KITTI-360 rehearsal they fixed the rotations and the height but lost the forward
    # translation): points on a plane only (surface variation of their neighbours <= this; 1 = every point) ...
    max_surface_variation: float = 1.0
    # ... and not seen edge-on (|cos| of the camera ray and the surface normal >= this; 0 = every observation)
    min_incidence_cos: float = 0.0
    # > 0: the observations are fixed between two visibility updates, taken at least this many pixels inside the
    # image, and none is dropped when a pose step moves it towards the border. 0: an observation a step pushes out
    # of the image leaves the loss, which then favours poses that push the noisiest (near, peripheral) observations
    # out (docs/experiments.md, "Stage 0's bias").
    view_margin_px: float = 0.0
    # Where time is calibrated (`pose.time_offsets`): stage 0 moves the cameras' dt corrections with E_cor; false
    # leaves them to stage 1 and the refinement (docs/experiments.md, "Time offsets: the cameras' common offset")
    calibrate_time: bool = True


@dataclass
class RefineConfig:
    """After stage 2: the photometric alignment again, with each subsequence's refined trajectory applied."""

    enabled: bool = True  # run the refinement
    blur_px: list[float] = _field(default_factory=lambda: [1.0, 0.5])  # near the optimum: the fine levels only
    lr_scale: float = 0.3  # photometric.lr times this (smaller steps)
    points: int = 0  # LiDAR points per subsequence (0: photometric.points)
    # Adam rate (units) of T_cor's per-sample residuals: the trajectory moves with E_cor (cameras and scans
    # together: a photometric bundle adjustment on the LiDAR points); 0 keeps stage 2's trajectory
    trajectory_lr: float = 0.05
    trajectory_prior: float = 0.1  # L2 pull of the translation residuals to stage 2's (gauge)
    trajectory_rotation_prior: float = 0.1  # L2 pull of the rotation residuals to stage 2's


@dataclass
class AcceptanceConfig:
    """The held-out test after the last stage (drivepose.nerf.acceptance): the result is kept only if it explains
    held-out LiDAR points' colours better than the input poses, by `min_z` standard errors."""

    enabled: bool = True  # run the test (off: the result is always kept)
    min_z: float = 3.0  # required z-score of the held-out gain
    points: int = 30000  # held-out LiDAR points per subsequence


@dataclass
class FieldFitConfig:
    """Fitting a neural field to a subsequence's images and LiDAR scans."""

    device: str = "auto"  # auto | cpu | cuda (cuda:N)
    seed: int = 0  # seeds torch and numpy; a run is deterministic for a seed on one device
    deterministic: bool = True  # torch.use_deterministic_algorithms (warn-only on CUDA)
    images: ImagesConfig = _field(default_factory=ImagesConfig)
    sampling: SamplingConfig = _field(default_factory=SamplingConfig)
    field: FieldConfig = _field(default_factory=FieldConfig)
    pose: PoseConfig = _field(default_factory=PoseConfig)
    losses: LossConfig = _field(default_factory=LossConfig)
    schedule: ScheduleConfig = _field(default_factory=ScheduleConfig)
    safety: SafetyConfig = _field(default_factory=SafetyConfig)
    execution: ExecutionConfig = _field(default_factory=ExecutionConfig)

    # how a run executes, not what it computes: left out of checkpoint keys and result caches
    # (drivepose.config.execution_fields)
    EXECUTION_FIELDS: ClassVar[tuple[str, ...]] = ("device", "execution")
    # the flat keys of earlier releases and their sections: `--set` and YAML files with an old key get an error
    # that names the new one (drivepose.config)
    RENAMED_KEYS: ClassVar[dict[str, str]] = {}


@dataclass
class NerfConfig(FieldFitConfig):
    """Neural-rendering refinement: photometric alignment, extrinsics (stage 1), trajectory (stage 2), refinement,
    held-out acceptance test."""

    stage: Literal["calibration", "trajectory", "both"] = "both"  # which stages to run
    photometric: PhotometricConfig = _field(default_factory=PhotometricConfig)
    calibration: CalibrationConfig = _field(default_factory=CalibrationConfig)
    trajectory: TrajectoryConfig = _field(default_factory=TrajectoryConfig)
    refine: RefineConfig = _field(default_factory=RefineConfig)
    acceptance: AcceptanceConfig = _field(default_factory=AcceptanceConfig)
    schedule: ScheduleConfig = _field(default_factory=lambda: ScheduleConfig(pose_warmup=1.0))


def _renamed(section: str, names: str, **aliases: str) -> dict[str, str]:
    """{old flat key: new dotted key} of a section whose fields kept their names (`names`) or lost a prefix."""
    out = {n: f"{section}.{n}" for n in names.split()}
    out.update({old: f"{section}.{new}" for old, new in aliases.items()})
    return out


FIELD_FIT_RENAMED = {
    **_renamed("sampling", "camera_samples surface_before_m surface_after_m lidar_surface_samples lidar_free_samples "
               "lidar_window_m near_m far_m occupancy_voxel_m occupancy_dilation lidar_max_points_per_scan "
               "dynamic_margin_m"),
    **_renamed("field", "cell_sizes_m plane_channels plane_combine max_plane_resolution hidden geo_features "
               "appearance appearance_dim density_bias grid_lr mlp_lr", field_lr_final_ratio="lr_final_ratio"),
    **_renamed("pose", "translation_unit_m rotation_unit_rad trajectory_rotation_unit_rad trajectory_frequencies "
               "trajectory_hidden trajectory_layers trajectory_residuals extrinsic_lr extrinsic_lr_final trajectory_lr "
               "trajectory_residual_lr trajectory_lr_final_ratio trajectory_prior_weight"),
    **_renamed("losses", "rgb_weight depth_weight line_of_sight_weight line_of_sight_eps_start_m "
               "line_of_sight_eps_end_m"),
    **_renamed("schedule", "geometry_warmup pose_warmup trajectory_start pose_ramp coarse_to_fine_start "
               "coarse_to_fine_end coarse_levels_always_on frequency_start frequency_end image_blur_px image_blur_end"),
    **_renamed("safety", "divergence_factor max_correction_deg max_correction_m"),
    **_renamed("execution", "checkpoint_every log_every subsequence_workers"),
}
FieldFitConfig.RENAMED_KEYS = FIELD_FIT_RENAMED

# `trajectory_lr` is a pose learning rate: the pose section's entry wins over the trajectory stage's prefix
RENAMED_KEYS = {
    **_renamed("calibration", "camera_rays lidar_rays first_round_fraction later_pose_warmup later_extrinsic_lr_scale",
               calibration_iterations="iterations", calibration_subsequences="subsequences",
               per_subsequence_calibration="per_subsequence", calibration_split="split",
               calibration_trajectory_from_cameras="trajectory_from_cameras", calibration_rounds="rounds"),
    **_renamed("trajectory", "edge_blend_s", trajectory_iterations="iterations",
               trajectory_iterations_cold="iterations_cold", trajectory_camera_rays="camera_rays",
               trajectory_lidar_rays="lidar_rays", warm_start_trajectory="warm_start"),
    **_renamed("photometric", "", photometric_init="enabled", photometric_solver="solver",
               photometric_iterations="iterations", photometric_blur_px="blur_px", photometric_points="points",
               photometric_lr="lr"),
    **_renamed("refine", "", photometric_refine="enabled", photometric_refine_blur_px="blur_px",
               photometric_refine_lr_scale="lr_scale", photometric_refine_points="points",
               photometric_refine_trajectory_lr="trajectory_lr", photometric_refine_trajectory_prior="trajectory_prior",
               photometric_refine_trajectory_rotation_prior="trajectory_rotation_prior"),
    **_renamed("acceptance", "", acceptance_check="enabled", acceptance_min_z="min_z", acceptance_points="points"),
    **FIELD_FIT_RENAMED,
}
NerfConfig.RENAMED_KEYS = RENAMED_KEYS


class ConfigChecker:
    """`check(cond, key, what, fix)` raising a `ConfigError` that names the config (`label`; default its class
    name, or for a plugin's `Config` its package: `soac`) and the dotted key; plus the checks several configs
    share. Plugin validators use it too."""

    def __init__(self, config, label: str | None = None):
        cls = type(config)
        if label is None:
            label = cls.__module__.split(".")[-2] if cls.__name__ == "Config" and "." in cls.__module__ \
                else cls.__name__
        self.where = f"{label} config"

    def __call__(self, cond: bool, key: str, what: str, fix: str) -> None:
        if not cond:
            raise ConfigError(what, f"{self.where}: {key}", fix)

    def at_least(self, section, prefix: str, names: str, minimum: float = 1) -> None:
        for name in names.split():
            value = getattr(section, name)
            self(value >= minimum, f"{prefix}{name}", f"{prefix}{name} = {value}", f"use at least {minimum}")

    def fractions(self, section, prefix: str, names: str) -> None:
        for name in names.split():
            value = getattr(section, name)
            self(0.0 <= value <= 1.0, f"{prefix}{name}", f"{prefix}{name} = {value}", "use a fraction 0..1")

    def device(self, device: str) -> None:
        self(device in ("auto", "cpu") or device.startswith("cuda"), "device", f"unknown device {device!r}",
             "use auto, cpu or cuda")

    def images(self, images: ImagesConfig) -> None:
        d = images.downscale
        self(d is None or (isinstance(d, int) and not isinstance(d, bool) and d >= 1), "images.downscale",
             f"images.downscale = {d!r}", "use an integer >= 1 (1 = the stored images), or null for the dataset's "
             "default")

    def cell_sizes(self, field: FieldConfig) -> None:
        cells = field.cell_sizes_m
        self(len(cells) >= 1 and all(c > 0 for c in cells), "field.cell_sizes_m", f"cell sizes {cells}",
             "give one or more positive sizes, coarse to fine")


def validate_field_fit(config: FieldFitConfig) -> FieldFitConfig:
    """The checks every field fit needs; raises a `ConfigError` naming the key and the fix."""
    check = ConfigChecker(config)
    check.device(config.device)
    check.images(config.images)
    check.at_least(config.sampling, "sampling.", "camera_samples lidar_surface_samples lidar_free_samples")
    check.at_least(config.field, "field.", "plane_channels hidden")
    check.at_least(config.execution, "execution.", "log_every")
    check.at_least(config.execution, "execution.", "subsequence_workers", 0)
    check.cell_sizes(config.field)
    check.fractions(config.schedule, "schedule.", "geometry_warmup pose_warmup trajectory_start coarse_to_fine_start "
                    "coarse_to_fine_end frequency_start frequency_end")
    check(config.sampling.near_m < config.sampling.far_m, "sampling.near_m", "sampling.near_m is not below far_m",
          "lower sampling.near_m or raise sampling.far_m")
    return config


def validate(config: NerfConfig) -> NerfConfig:
    """`validate_field_fit`, then the two-stage run's own checks."""
    validate_field_fit(config)
    check = ConfigChecker(config)
    check(config.stage in ("calibration", "trajectory", "both"), "stage", f"unknown stage {config.stage!r}",
          "use calibration, trajectory or both")
    check.at_least(config.calibration, "calibration.", "iterations camera_rays lidar_rays")
    check.at_least(config.trajectory, "trajectory.", "iterations iterations_cold camera_rays lidar_rays")
    check.at_least(config.photometric, "photometric.", "points")
    check.at_least(config.acceptance, "acceptance.", "points")
    check.at_least(config.refine, "refine.", "points trajectory_lr trajectory_prior trajectory_rotation_prior", 0)
    check(config.pose.time_offsets in ("auto", "on", "off"), "pose.time_offsets",
          f"pose.time_offsets = {config.pose.time_offsets!r}", "use auto, on or off")
    check(config.pose.time_unit_s > 0, "pose.time_unit_s", f"pose.time_unit_s = {config.pose.time_unit_s}",
          "use a positive number of seconds per unit (0.005)")
    check(config.pose.sweep_motion_window_s >= 0, "pose.sweep_motion_window_s",
          f"pose.sweep_motion_window_s = {config.pose.sweep_motion_window_s}", "use 0 (off) or a window in seconds")
    check(config.refine.trajectory_lr == 0 or config.photometric.solver == "adam", "refine.trajectory_lr",
          f"a trained trajectory (refine.trajectory_lr > 0) with photometric.solver = {config.photometric.solver}",
          "set photometric.solver=adam or refine.trajectory_lr=0")
    return config


def two_stage_demo_overrides(calibration_iterations: int, trajectory_iterations: int) -> dict[str, list[str]]:
    """The `demo_overrides` of a two-stage optimizer plugin (`drivepose demo`): `full` on the default scene with
    these field-stage iterations per subsequence (cold stage 2: as many as stage 1) and a shorter photometric
    alignment; `quick` and `test` on the tiny scene, the same for every two-stage method."""
    return {
        "full": [f"calibration.iterations={calibration_iterations}", f"trajectory.iterations={trajectory_iterations}",
                 f"trajectory.iterations_cold={calibration_iterations}", "photometric.iterations=200"],
        "quick": ["calibration.iterations=60", "trajectory.iterations=15", "trajectory.iterations_cold=60",
                  "calibration.camera_rays=1024", "calibration.lidar_rays=512", "trajectory.camera_rays=512",
                  "trajectory.lidar_rays=1024", "execution.checkpoint_every=30", "photometric.iterations=80",
                  "photometric.points=10000"],
        "test": ["calibration.iterations=12", "trajectory.iterations=4", "trajectory.iterations_cold=12",
                 "calibration.camera_rays=256", "calibration.lidar_rays=128", "trajectory.camera_rays=128",
                 "trajectory.lidar_rays=256", "sampling.camera_samples=8", "sampling.lidar_surface_samples=6",
                 "sampling.lidar_free_samples=2", "field.cell_sizes_m=[1.6, 0.4]", "field.plane_channels=4",
                 "field.hidden=16", "execution.checkpoint_every=0", "execution.log_every=4",
                 "photometric.iterations=4", "photometric.points=2000", "photometric.blur_px=[2.0]",
                 "refine.blur_px=[1.0]"],
    }
