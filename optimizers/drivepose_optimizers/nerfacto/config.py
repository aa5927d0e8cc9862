"""Configuration of the `nerfacto` optimizer (a dataclass; `--set key=value` overrides any field).

No heavy imports and no `from __future__ import annotations`: the CLI's `--set` coercion reads the real types.
The pose-correction defaults are nerfstudio's (nerfstudio/cameras/camera_optimizers.py `CameraOptimizerConfig`,
mode SO3xR3, trans_l2_penalty 1e-2, rot_l2_penalty 1e-3; method_configs.py nerfacto `camera_opt`: Adam lr 1e-3,
eps 1e-15, ExponentialDecayScheduler to 1e-4 over 5000 steps). The field is drivepose's tri-plane field (the one
MOISST uses), not nerfacto's hash grid; its defaults follow `drivepose.nerf.config.NerfConfig`.
"""
import dataclasses
from dataclasses import dataclass, field
from typing import List, Literal

from drivepose.errors import ConfigError


@dataclass
class Config:
    """Nerfacto-style baseline: one pose correction per image, camera RGB only (no LiDAR, no rig constraint)."""

    device: str = "auto"  # auto | cpu | cuda (cuda:N)
    seed: int = 0  # seeds torch and numpy; a run is deterministic for a seed on one device
    iterations: int = 1500  # per subsequence (each has its own field and its own per-image corrections)
    camera_rays: int = 2048  # rays per iteration
    # --- pose corrections (nerfstudio CameraOptimizer, mode SO3xR3: translation + rotation vector per image,
    # applied in the world frame: origin + t, direction rotated by exp(phi))
    pose_lr: float = 1e-3  # Adam, on metres and radians directly (no units), as nerfstudio
    pose_lr_final: float = 1e-4  # exponential (log-linear) decay to this ...
    pose_lr_decay_steps: int = 5000  # ... over this many steps (then held), nerfstudio's schedule
    pose_warmup: float = 0.0  # fraction of the iterations before the poses move (nerfstudio: 0)
    trans_l2_penalty: float = 1e-2  # x mean over images of |t| (m); nerfstudio's "L2" is the norm, not squared
    rot_l2_penalty: float = 1e-3  # x mean over images of |phi| (rad)
    # --- sampling (proposal-style, drivepose.nerf.proposal)
    proposal_samples: List[int] = field(default_factory=lambda: [64, 32])  # density-only rounds, no gradient
    camera_samples: int = 24  # final samples per ray (these carry gradients)
    linear_until_m: float = 5.0  # samples are linear in distance up to here, then uniform in disparity
    uniform_mix: float = 0.1  # share of each resampling PDF spread uniformly (keeps exploring free space)
    near_m: float = 0.3
    far_m: float = 60.0  # samples stop at the field box or here; beyond is the sky model
    # --- field box from the camera positions only (no LiDAR), in the subsequence's local frame (x along travel)
    box_along_m: float = 50.0  # beyond the first / last camera along the direction of travel
    box_lateral_m: float = 20.0  # either side of the cameras
    box_below_m: float = 3.0  # below the lowest camera (the road)
    box_above_m: float = 15.0  # above the lowest camera
    # --- field (drivepose.nerf.field.TriplaneField + SkyModel, as MOISST)
    cell_sizes_m: List[float] = field(default_factory=lambda: [1.6, 0.4, 0.1])
    plane_channels: int = 8
    plane_combine: Literal["product", "sum"] = "product"
    max_plane_resolution: int = 1024
    hidden: int = 64
    geo_features: int = 15
    appearance_dim: int = 8  # per-camera appearance embedding
    density_bias: float = -1.0
    grid_lr: float = 0.02
    mlp_lr: float = 0.005
    field_lr_final_ratio: float = 0.3  # exponential decay of the field learning rates over the run
    # --- losses
    rgb_weight: float = 1.0  # photometric MSE
    distortion_weight: float = 0.002  # mip-NeRF 360 distortion loss (nerfacto's distortion_loss_mult)
    # --- safety and bookkeeping
    divergence_factor: float = 20.0  # loss above this x its best running average = diverged
    max_correction_deg: float = 20.0  # a per-image correction larger than this (or max_correction_m) = diverged
    max_correction_m: float = 2.0
    checkpoint_every: int = 250  # iterations between checkpoints in the workdir (0 = only between subsequences)
    log_every: int = 10  # iterations between progress updates / record entries
    deterministic: bool = True  # torch.use_deterministic_algorithms (warn-only on CUDA)


def validate(config: Config) -> Config:
    def check(cond, name, what, fix):
        if not cond:
            raise ConfigError(what, f"nerfacto config: {name}", fix)

    check(config.device == "auto" or config.device == "cpu" or config.device.startswith("cuda"), "device",
          f"unknown device {config.device!r}", "use auto, cpu or cuda")
    for name in ("iterations", "camera_rays", "camera_samples", "plane_channels", "hidden", "log_every",
                 "pose_lr_decay_steps"):
        check(getattr(config, name) >= 1, name, f"{name} = {getattr(config, name)}", "use at least 1")
    check(len(config.proposal_samples) >= 1 and all(n >= 2 for n in config.proposal_samples), "proposal_samples",
          f"proposal rounds {config.proposal_samples}", "give one or more sample counts of at least 2")
    check(len(config.cell_sizes_m) >= 1 and all(c > 0 for c in config.cell_sizes_m), "cell_sizes_m",
          f"cell sizes {config.cell_sizes_m}", "give one or more positive sizes, coarse to fine")
    check(0.0 <= config.pose_warmup <= 1.0, "pose_warmup", f"pose_warmup = {config.pose_warmup}",
          "use a fraction 0..1")
    check(0.0 <= config.uniform_mix < 1.0, "uniform_mix", f"uniform_mix = {config.uniform_mix}", "use 0 <= x < 1")
    check(config.pose_lr >= 0 and config.pose_lr_final > 0, "pose_lr", "pose learning rates must be >= 0 (final > 0)",
          "use e.g. pose_lr=1e-3, pose_lr_final=1e-4")
    check(config.near_m < config.far_m, "near_m", "near_m is not below far_m", "lower near_m or raise far_m")
    check(config.linear_until_m > 0, "linear_until_m", f"linear_until_m = {config.linear_until_m}", "use > 0")
    for name in ("box_along_m", "box_lateral_m", "box_below_m", "box_above_m"):
        check(getattr(config, name) > 0, name, f"{name} = {getattr(config, name)}", "use a positive distance")
    return config


def as_dict(config: Config) -> dict:
    return dataclasses.asdict(config)
