"""Configuration of the novel-view-synthesis metrics `psnr`, `ssim`, `lpips` (imports nothing heavy).

No `from __future__ import annotations` here: the CLI's `--set key=value` coercion reads the real field types.
`NvsConfig` subclasses the shared field-fit configuration (`drivepose.nerf.config.FieldFitConfig`), so every field
setting can be changed with `--set psnr.<section>.<key>=...` (`psnr.field.cell_sizes_m`,
`psnr.sampling.camera_samples`, `psnr.images.downscale`: the image size of the fit and of the scores, null = the
paper's MOISST factor of the scene's dataset). The pose learning rates are forced to 0: the protocol freezes the
evaluated poses. The three metrics share ONE field fit and rendering when their fit settings (`fit_settings`:
every field of `NvsConfig` but the execution ones) are equal.
"""
import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

from drivepose.config import result_config_dict
from drivepose.nerf.config import FIELD_FIT_RENAMED, FieldFitConfig, PoseConfig, ScheduleConfig

# The pose learning rates the fit forces to zero (frozen poses), whatever the config says.
FROZEN_POSE_LEARNING_RATES = {"extrinsic_lr": 0.0, "extrinsic_lr_final": 0.0, "trajectory_lr": 0.0,
                              "trajectory_residual_lr": 0.0}


@dataclass
class NvsConfig(FieldFitConfig):
    """Neural field fitted with the evaluated poses frozen (LiDAR-supervised, one appearance embedding per camera)
    on one camera frame out of two, scored on the other frames (dynamic-object pixels excluded)."""

    iterations: int = 500  # field-fit iterations (the cost: ~0.2 s each on 2 idle CPU cores at 2048 camera rays)
    camera_rays: int = 2048  # camera rays per iteration
    lidar_rays: int = 1024  # LiDAR rays per iteration
    holdout_every: int = 2  # per camera, one frame out of this many is held out (2 = the paper's one in two)
    holdout_offset: int = 1  # position of the held-out frame in each group (0-based, time order per camera)
    cameras: tuple[str, ...] = ()  # cameras to train on and score; empty = every camera of the pose set
    min_held_out_images: int = 1  # fewer held-out images in the subsequence: the metric is unavailable
    render_chunk: int = 4096  # rays per rendering chunk (memory and cache use only)
    # the poses are exact as far as the metric knows: the density is pinned by the LiDAR first (geometry_warmup)
    # and the finer levels ramp in sooner, so the budget goes to the images
    schedule: ScheduleConfig = field(default_factory=lambda: ScheduleConfig(
        geometry_warmup=0.05, coarse_to_fine_start=0.0, coarse_to_fine_end=0.3))
    # the evaluated poses are frozen: the pose learning rates are 0 whatever is set
    pose: PoseConfig = field(default_factory=lambda: PoseConfig(**FROZEN_POSE_LEARNING_RATES))

    RENAMED_KEYS: ClassVar[dict[str, str]] = FIELD_FIT_RENAMED


@dataclass
class PsnrConfig(NvsConfig):
    """PSNR (dB) of the held-out images rendered by the field: per image over its static pixels, then the mean."""


@dataclass
class SsimConfig(NvsConfig):
    """SSIM (scikit-image `structural_similarity`, Gaussian window sigma 1.5, data range 1) of the held-out images,
    averaged over each image's static pixels, then over the images."""


@dataclass
class LpipsBackbone:
    """The LPIPS network."""

    net: Literal["alex", "vgg", "squeeze"] = "alex"  # LPIPS backbone
    # a randomly initialised backbone (no ImageNet weights needed): checks the plumbing, not a real score
    pnet_rand: bool = False
    seed: int = 0  # seed of the random backbone (pnet_rand)


@dataclass
class LpipsConfig(NvsConfig):
    """LPIPS (the `lpips` package) of the held-out images: its spatial map averaged over each image's static
    pixels, then over the images."""

    backbone: LpipsBackbone = field(default_factory=LpipsBackbone)

    RENAMED_KEYS: ClassVar[dict[str, str]] = {**FIELD_FIT_RENAMED, "lpips_net": "backbone.net",
                                              "lpips_pnet_rand": "backbone.pnet_rand", "lpips_seed": "backbone.seed"}


def fit_settings(config: NvsConfig) -> dict[str, Any]:
    """What the field fit depends on: every `NvsConfig` field but the execution ones (a subclass's own fields, such
    as LPIPS's backbone, do not change the fit)."""
    fit_fields = {f.name for f in dataclasses.fields(NvsConfig)}
    return {k: v for k, v in result_config_dict(config).items() if k in fit_fields}


def frozen_poses(config: NvsConfig) -> NvsConfig:
    """`config` with the pose learning rates at 0."""
    return dataclasses.replace(config, pose=dataclasses.replace(config.pose, **FROZEN_POSE_LEARNING_RATES))


def validate(config: NvsConfig) -> NvsConfig:
    """The shared field checks, then the protocol's own; a `ConfigError` names the field and the fix."""
    from drivepose.nerf.config import ConfigChecker, validate_field_fit

    validate_field_fit(config)
    check = ConfigChecker(config)
    check.at_least(config, "", "iterations camera_rays lidar_rays render_chunk min_held_out_images")
    check(config.holdout_every >= 2, "holdout_every", f"holdout_every = {config.holdout_every}",
          "use 2 or more (2 = one frame in two held out)")
    check(0 <= config.holdout_offset < config.holdout_every, "holdout_offset",
          f"holdout_offset = {config.holdout_offset}", f"use 0 .. {config.holdout_every - 1}")
    return config


__all__ = ["NvsConfig", "PsnrConfig", "SsimConfig", "LpipsConfig", "LpipsBackbone", "fit_settings", "frozen_poses",
           "validate"]
