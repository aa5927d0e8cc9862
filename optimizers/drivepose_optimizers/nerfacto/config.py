"""Configuration of the `nerfacto` optimizer, in sections (`--set pose.lr=1e-3`, `--set field.hidden=32`).

No heavy imports and no `from __future__ import annotations`: the CLI's `--set` coercion reads the real types.
The pose-correction defaults are nerfstudio's (nerfstudio/cameras/camera_optimizers.py `CameraOptimizerConfig`,
mode SO3xR3, trans_l2_penalty 1e-2, rot_l2_penalty 1e-3; method_configs.py nerfacto `camera_opt`: Adam lr 1e-3,
eps 1e-15, ExponentialDecayScheduler to 1e-4 over 5000 steps). The field is drivepose's tri-plane field
(`drivepose.nerf.config.FieldConfig`, the one MOISST uses), not nerfacto's hash grid.
"""
from dataclasses import dataclass
from dataclasses import field as _field
from typing import ClassVar

from drivepose.nerf.config import ConfigChecker, FieldConfig, ImagesConfig, SafetyConfig


@dataclass
class CameraPoseConfig:
    """One pose correction per image (nerfstudio CameraOptimizer, mode SO3xR3: translation + rotation vector,
    applied in the world frame: origin + t, direction rotated by exp(phi))."""

    lr: float = 1e-3  # Adam, on metres and radians directly (no units), as nerfstudio
    lr_final: float = 1e-4  # exponential (log-linear) decay to this ...
    lr_decay_steps: int = 5000  # ... over this many steps (then held), nerfstudio's schedule
    warmup: float = 0.0  # fraction of the iterations before the poses move (nerfstudio: 0)
    trans_l2_penalty: float = 1e-2  # x mean over images of |t| (m); nerfstudio's "L2" is the norm, not squared
    rot_l2_penalty: float = 1e-3  # x mean over images of |phi| (rad)


@dataclass
class ProposalSamplingConfig:
    """Proposal-style sampling along camera rays (drivepose.nerf.proposal)."""

    proposal_samples: list[int] = _field(default_factory=lambda: [64, 32])  # density-only rounds, no gradient
    camera_samples: int = 24  # final samples per ray (these carry gradients)
    linear_until_m: float = 5.0  # samples are linear in distance up to here, then uniform in disparity
    uniform_mix: float = 0.1  # share of each resampling PDF spread uniformly (keeps exploring free space)
    near_m: float = 0.3  # no sample closer than this to the camera
    far_m: float = 60.0  # samples stop at the field box or here; beyond is the sky model


@dataclass
class BoxConfig:
    """The field box from the camera positions only (no LiDAR), in the subsequence's local frame (x along travel)."""

    along_m: float = 50.0  # beyond the first / last camera along the direction of travel
    lateral_m: float = 20.0  # either side of the cameras
    below_m: float = 3.0  # below the lowest camera (the road)
    above_m: float = 15.0  # above the lowest camera


@dataclass
class NerfactoLossConfig:
    """Weights of the losses."""

    rgb_weight: float = 1.0  # photometric MSE
    distortion_weight: float = 0.002  # mip-NeRF 360 distortion loss (nerfacto's distortion_loss_mult)


@dataclass
class NerfactoExecutionConfig:
    """How a run executes, not what it computes: checkpoint keys leave this section out."""

    checkpoint_every: int = 250  # iterations between checkpoints in the workdir (0 = only between subsequences)
    log_every: int = 10  # iterations between progress updates / record entries


@dataclass
class Config:
    """Nerfacto-style baseline: one pose correction per image, camera RGB only (no LiDAR, no rig constraint)."""

    device: str = "auto"  # auto | cpu | cuda (cuda:N)
    seed: int = 0  # seeds torch and numpy; a run is deterministic for a seed on one device
    deterministic: bool = True  # torch.use_deterministic_algorithms (warn-only on CUDA)
    iterations: int = 1500  # per subsequence (each has its own field and its own per-image corrections)
    camera_rays: int = 2048  # rays per iteration
    images: ImagesConfig = _field(default_factory=ImagesConfig)  # null downscale: MOISST's per-dataset default
    pose: CameraPoseConfig = _field(default_factory=CameraPoseConfig)
    sampling: ProposalSamplingConfig = _field(default_factory=ProposalSamplingConfig)
    box: BoxConfig = _field(default_factory=BoxConfig)
    field: FieldConfig = _field(default_factory=FieldConfig)
    losses: NerfactoLossConfig = _field(default_factory=NerfactoLossConfig)
    safety: SafetyConfig = _field(default_factory=SafetyConfig)
    execution: NerfactoExecutionConfig = _field(default_factory=NerfactoExecutionConfig)

    EXECUTION_FIELDS: ClassVar[tuple[str, ...]] = ("device", "execution")
    RENAMED_KEYS: ClassVar[dict[str, str]] = {
        "pose_lr": "pose.lr", "pose_lr_final": "pose.lr_final", "pose_lr_decay_steps": "pose.lr_decay_steps",
        "pose_warmup": "pose.warmup", "trans_l2_penalty": "pose.trans_l2_penalty",
        "rot_l2_penalty": "pose.rot_l2_penalty",
        **{k: f"sampling.{k}" for k in ("proposal_samples", "camera_samples", "linear_until_m", "uniform_mix",
                                        "near_m", "far_m")},
        **{f"box_{k}": f"box.{k}" for k in ("along_m", "lateral_m", "below_m", "above_m")},
        **{k: f"field.{k}" for k in ("cell_sizes_m", "plane_channels", "plane_combine", "max_plane_resolution",
                                     "hidden", "geo_features", "appearance_dim", "density_bias", "grid_lr",
                                     "mlp_lr")},
        "field_lr_final_ratio": "field.lr_final_ratio", "rgb_weight": "losses.rgb_weight",
        "distortion_weight": "losses.distortion_weight",
        **{k: f"safety.{k}" for k in ("divergence_factor", "max_correction_deg", "max_correction_m")},
        "checkpoint_every": "execution.checkpoint_every", "log_every": "execution.log_every"}


def validate(config: Config) -> Config:
    check = ConfigChecker(config, "nerfacto")
    s, p, f = config.sampling, config.pose, config.field
    check.device(config.device)
    check.images(config.images)
    check.at_least(config, "", "iterations camera_rays")
    check.at_least(s, "sampling.", "camera_samples")
    check.at_least(f, "field.", "plane_channels hidden")
    check.at_least(config.execution, "execution.", "log_every")
    check.at_least(p, "pose.", "lr_decay_steps")
    check(len(s.proposal_samples) >= 1 and all(n >= 2 for n in s.proposal_samples), "sampling.proposal_samples",
          f"proposal rounds {s.proposal_samples}", "give one or more sample counts of at least 2")
    check.cell_sizes(f)
    check(f.appearance == "embedding", "field.appearance", f"field.appearance = {f.appearance!r}",
          "nerfacto supports the per-camera embedding only: use embedding")
    check(0.0 <= p.warmup <= 1.0, "pose.warmup", f"pose.warmup = {p.warmup}", "use a fraction 0..1")
    check(0.0 <= s.uniform_mix < 1.0, "sampling.uniform_mix", f"sampling.uniform_mix = {s.uniform_mix}",
          "use 0 <= x < 1")
    check(p.lr >= 0 and p.lr_final > 0, "pose.lr", "pose learning rates must be >= 0 (final > 0)",
          "use e.g. pose.lr=1e-3, pose.lr_final=1e-4")
    check(s.near_m < s.far_m, "sampling.near_m", "sampling.near_m is not below far_m",
          "lower sampling.near_m or raise sampling.far_m")
    check(s.linear_until_m > 0, "sampling.linear_until_m", f"sampling.linear_until_m = {s.linear_until_m}",
          "use > 0")
    for name in ("along_m", "lateral_m", "below_m", "above_m"):
        value = getattr(config.box, name)
        check(value > 0, f"box.{name}", f"box.{name} = {value}", "use a positive distance")
    return config
