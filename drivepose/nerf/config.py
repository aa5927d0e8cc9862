"""Configuration of the neural-field optimisation shared by `moisst`, `soac` and the NVS metrics (a dataclass;
`--set key=value` overrides any field). Each plugin subclasses `NerfConfig` for its own defaults and docstring.

No heavy imports and no `from __future__ import annotations`: the CLI's `--set` coercion reads the real types.
Learning rates of the pose corrections are in *units* (`translation_unit_m`, `rotation_unit_rad`): an Adam step
of lr 0.1 moves an extrinsic by ~0.1 unit.
"""
import dataclasses
from dataclasses import dataclass, field
from typing import List, Literal

from drivepose.errors import ConfigError


@dataclass
class NerfConfig:
    """Neural-rendering refinement of extrinsics (stage 1) and trajectory (stage 2)."""

    stage: Literal["calibration", "trajectory", "both"] = "both"  # which stages to run
    device: str = "auto"  # auto | cpu | cuda (cuda:N)
    seed: int = 0  # seeds torch and numpy; a run is deterministic for a seed on one device
    # --- subsequences
    calibration_subsequences: int = 0  # how many subsequences stage 1 optimises together (0 = all), evenly spread
    per_subsequence_calibration: bool = False  # one E_cor per subsequence (vehicles differ); output = median
    warm_start_trajectory: bool = True  # stage 2 continues stage 1's field and T_cor where it has them
    # with nothing coupling the subsequences in stage 1 (E_cor frozen there, or per-subsequence calibration): run
    # it per subsequence (same iterations and rays per subsequence, their own random numbers), each followed by its
    # stage 2, so subsequence_workers can run them side by side; false: one joint stage 1 (as before session 9)
    calibration_split: bool = True
    # --- iterations and batches
    calibration_iterations: int = 1500  # stage 1 iterations (all its subsequences together)
    trajectory_iterations: int = 300  # stage 2 iterations per subsequence
    trajectory_iterations_cold: int = 1500  # stage 2 iterations for a subsequence without a stage 1 warm start
    camera_rays: int = 2048  # camera rays per iteration, split over the subsequences of the stage
    lidar_rays: int = 1024  # LiDAR rays per iteration, split likewise
    trajectory_camera_rays: int = 1024  # stage 2 (one subsequence at a time) camera rays per iteration
    trajectory_lidar_rays: int = 4096  # stage 2 LiDAR rays per iteration: scan alignment is what fixes jitter
    # --- sampling
    camera_samples: int = 24  # samples per camera ray, stratified around the LiDAR occupancy hit
    surface_before_m: float = 0.3  # camera samples start this far before the first occupied voxel
    surface_after_m: float = 0.3  # ... and end this far behind the end of that run of occupied voxels
    lidar_surface_samples: int = 12  # LiDAR samples in [range - window, range + window]
    lidar_free_samples: int = 4  # LiDAR samples in the free space [near, range - window]
    lidar_window_m: float = 0.8  # half width of the LiDAR surface window
    near_m: float = 0.3
    far_m: float = 60.0  # field box: LiDAR points within this horizontal distance of the trajectory
    occupancy_voxel_m: float = 0.2  # LiDAR occupancy grid voxel size
    occupancy_dilation: int = 1  # voxels of dilation (covers initial pose errors of ~ this size)
    lidar_max_points_per_scan: int = 0  # random subset of each scan (0 = all); memory only
    dynamic_margin_m: float = 0.5  # LiDAR points inside moving boxes grown by this margin are dropped
    # --- field
    cell_sizes_m: List[float] = field(default_factory=lambda: [1.6, 0.4, 0.1])  # tri-plane levels, coarse to fine
    plane_channels: int = 8  # feature channels per plane
    plane_combine: Literal["product", "sum"] = "product"  # how a level's three plane samples combine
    max_plane_resolution: int = 1024  # cap of samples per plane axis
    hidden: int = 64  # decoder width
    geo_features: int = 15  # geometry features passed from the density to the colour decoder
    appearance: Literal["embedding", "affine"] = "embedding"  # per-camera appearance: decoder input or colour gain/bias
    appearance_dim: int = 8  # per-camera appearance embedding (appearance = embedding)
    density_bias: float = -1.0  # density = exp(raw + bias)
    # --- pose model
    translation_unit_m: float = 0.05  # one parameter unit of translation (E_cor and T_cor)
    rotation_unit_rad: float = 0.01  # one parameter unit of E_cor rotation
    trajectory_rotation_unit_rad: float = 0.005  # one parameter unit of T_cor rotation
    trajectory_frequencies: int = 4  # Fourier bands of T_cor's time input (annealed coarse to fine)
    trajectory_hidden: int = 64
    trajectory_layers: int = 2
    trajectory_residuals: bool = True  # per-sample residuals of T_cor at the rig timestamps (frame jitter)
    calibration_trajectory_from_cameras: bool = False  # stage 1: camera rays also move T_cor (else LiDAR only)
    # --- stage 0: LiDAR-anchored photometric alignment of the camera extrinsics (no field; drivepose/nerf/photometric.py)
    photometric_init: bool = False  # run it before stage 1 (calibration)
    photometric_solver: Literal["adam", "lbfgs"] = "adam"  # L-BFGS measured worse (docs/moisst.md, Session 3)
    photometric_iterations: int = 400  # solver iterations over all pyramid levels
    photometric_blur_px: List[float] = field(default_factory=lambda: [4.0, 2.0, 1.0, 0.5])  # pyramid, coarse to fine
    photometric_points: int = 30000  # LiDAR points per subsequence
    photometric_lr: float = 0.1  # Adam learning rate of E_cor (units)
    photometric_refine: bool = False  # after stage 2: the same alignment again, with the refined trajectory
    photometric_refine_blur_px: List[float] = field(default_factory=lambda: [1.0, 0.5])  # near the optimum: fine levels
    photometric_refine_lr_scale: float = 0.3  # ... and smaller steps
    photometric_refine_points: int = 0  # LiDAR points per subsequence in the refinement (0: photometric_points)
    # Adam rate (units) of T_cor's per-sample residuals in the refinement: the trajectory moves with E_cor (cameras
    # and scans together: a photometric bundle adjustment on the LiDAR points); 0 keeps stage 2's trajectory
    photometric_refine_trajectory_lr: float = 0.0
    photometric_refine_trajectory_prior: float = 1e-3  # L2 pull of the translation residuals to stage 2's (gauge)
    photometric_refine_trajectory_rotation_prior: float = 1e-3  # ... of the rotation residuals
    # --- held-out acceptance test after the last stage (drivepose/nerf/acceptance.py): the result is kept only if it
    # explains held-out LiDAR points' colours better than the input, by `acceptance_min_z` standard errors
    acceptance_check: bool = False  # MOISST turns it on
    acceptance_min_z: float = 3.0
    acceptance_points: int = 30000  # held-out LiDAR points per subsequence
    # --- calibration rounds
    calibration_rounds: int = 1  # stage 1 in rounds; each later round re-initialises the fields, keeps the poses
    first_round_fraction: float = 0.4  # share of stage 1's iterations in the first round (the rest split evenly)
    later_pose_warmup: float = 0.6  # later rounds: extrinsics frozen for this fraction of the round (field first)
    later_extrinsic_lr_scale: float = 0.3  # later rounds: extrinsic_lr times this (smaller kicks near the optimum)
    # --- image-space coarse-to-fine
    image_blur_px: float = 0.0  # Gaussian sigma (px) of the photometric targets at the start of a stage (0 = off)
    image_blur_end: float = 0.6  # ... decreasing linearly to sharp images at this fraction of the stage
    # --- losses
    rgb_weight: float = 1.0  # photometric MSE
    depth_weight: float = 0.05  # LiDAR expected-depth L1 (metres)
    line_of_sight_weight: float = 0.1  # URF-style free-space + surface term
    line_of_sight_eps_start_m: float = 0.4  # surface half width of the line-of-sight term, start ...
    line_of_sight_eps_end_m: float = 0.2  # ... and end of each stage (exponential decay)
    trajectory_prior_weight: float = 1e-3  # L2 on T_cor (units): holds directions the data does not fix
    # --- schedules (fractions of a stage's iterations)
    geometry_warmup: float = 0.0  # LiDAR rays only (4x as many, no camera rays) until here: density first
    pose_warmup: float = 0.2  # extrinsics frozen until here (geometry + colour warm up first)
    trajectory_start: float = 0.1  # T_cor frozen until here
    pose_ramp: float = 0.05  # pose learning rates ramp up linearly over this fraction
    coarse_to_fine_start: float = 0.2  # finer tri-plane levels ramp in from here ...
    coarse_to_fine_end: float = 0.6  # ... to here (BARF)
    coarse_levels_always_on: int = 1  # levels with weight 1 from the start
    frequency_start: float = 0.1  # T_cor's Fourier bands ramp in from here ...
    frequency_end: float = 0.6  # ... to here
    grid_lr: float = 0.02  # tri-plane Adam learning rate
    mlp_lr: float = 0.005  # decoders, sky, appearance
    field_lr_final_ratio: float = 0.3  # field learning rates decay exponentially to this ratio
    extrinsic_lr: float = 0.1  # Adam learning rate of E_cor (units)
    extrinsic_lr_final: float = 0.001  # ... cosine-decayed to this at the end of stage 1
    trajectory_lr: float = 0.002  # Adam learning rate of T_cor's MLP
    trajectory_residual_lr: float = 0.02  # Adam learning rate of T_cor's per-sample residuals (units)
    trajectory_lr_final_ratio: float = 0.01
    # --- safety and bookkeeping
    divergence_factor: float = 20.0  # loss above this x its best running average = diverged
    max_correction_deg: float = 20.0  # a correction larger than this (or max_correction_m) = diverged
    max_correction_m: float = 2.0
    checkpoint_every: int = 250  # iterations between checkpoints in the workdir (0 = only at stage ends)
    # the per-subsequence stages (stage 2, and a split stage 1) in this many spawned processes sharing the cores;
    # 0 = auto: on a CPU one per torch thread of this process (so 1 with OMP_NUM_THREADS=1), at most one per
    # subsequence, on CUDA 1; 1 = in this process. The result is the same as in this process with one torch thread.
    subsequence_workers: int = 0
    log_every: int = 10  # iterations between progress updates / record entries
    deterministic: bool = True  # torch.use_deterministic_algorithms (warn-only on CUDA)
    edge_blend_s: float = 1.0  # outside every subsequence, the nearest edge's correction fades out over this


# Fields that change how a run executes, not what it computes: checkpoint keys and benchmark caches ignore them.
EXECUTION_ONLY_FIELDS = ("checkpoint_every", "log_every", "subsequence_workers")


def validate(config: NerfConfig) -> NerfConfig:
    def check(cond, name, what, fix):
        if not cond:
            raise ConfigError(what, f"{type(config).__name__} config: {name}", fix)

    check(config.stage in ("calibration", "trajectory", "both"), "stage", f"unknown stage {config.stage!r}",
          "use calibration, trajectory or both")
    check(config.device == "auto" or config.device == "cpu" or config.device.startswith("cuda"), "device",
          f"unknown device {config.device!r}", "use auto, cpu or cuda")
    for name in ("calibration_iterations", "trajectory_iterations", "trajectory_iterations_cold"):
        check(getattr(config, name) >= 1, name, f"{name} = {getattr(config, name)}", "use at least 1")
    for name in ("camera_rays", "lidar_rays", "trajectory_camera_rays", "trajectory_lidar_rays", "camera_samples", "lidar_surface_samples", "lidar_free_samples",
                 "plane_channels", "hidden", "log_every"):
        check(getattr(config, name) >= 1, name, f"{name} = {getattr(config, name)}", "use at least 1")
    check(len(config.cell_sizes_m) >= 1 and all(c > 0 for c in config.cell_sizes_m), "cell_sizes_m",
          f"cell sizes {config.cell_sizes_m}", "give one or more positive sizes, coarse to fine")
    for name in ("geometry_warmup", "pose_warmup", "trajectory_start", "coarse_to_fine_start", "coarse_to_fine_end", "frequency_start",
                 "frequency_end"):
        check(0.0 <= getattr(config, name) <= 1.0, name, f"{name} = {getattr(config, name)}", "use a fraction 0..1")
    check(config.photometric_points >= 1, "photometric_points", f"photometric_points = {config.photometric_points}",
          "use at least 1")
    check(min(config.photometric_refine_trajectory_lr, config.photometric_refine_trajectory_prior,
              config.photometric_refine_trajectory_rotation_prior) >= 0,
          "photometric_refine_trajectory_lr", f"photometric_refine_trajectory_lr = "
          f"{config.photometric_refine_trajectory_lr}, priors {config.photometric_refine_trajectory_prior} / "
          f"{config.photometric_refine_trajectory_rotation_prior}", "use 0 (trajectory fixed) or a positive rate, and priors >= 0")
    check(config.photometric_refine_trajectory_lr == 0 or config.photometric_solver == "adam",
          "photometric_refine_trajectory_lr", "a trained trajectory (photometric_refine_trajectory_lr > 0) with "
          f"photometric_solver = {config.photometric_solver}", "set photometric_solver=adam or the rate to 0")
    check(config.photometric_refine_points >= 0, "photometric_refine_points",
          f"photometric_refine_points = {config.photometric_refine_points}", "use 0 (= photometric_points) or more")
    check(config.acceptance_points >= 1, "acceptance_points", f"acceptance_points = {config.acceptance_points}",
          "use at least 1")
    check(config.subsequence_workers >= 0, "subsequence_workers", f"subsequence_workers = {config.subsequence_workers}",
          "use 0 (auto), 1 (in this process) or more processes")
    check(config.near_m < config.far_m, "near_m", "near_m is not below far_m", "lower near_m or raise far_m")
    return config


def as_dict(config: NerfConfig) -> dict:
    return dataclasses.asdict(config)
