"""Configuration of the novel-view-synthesis metrics `psnr`, `ssim`, `lpips` (imports nothing heavy).

No `from __future__ import annotations` here: the CLI's `--set key=value` coercion reads the real field types.
`NvsConfig` subclasses the shared neural-field configuration (`drivepose.nerf.config.NerfConfig`), so every field
setting (`cell_sizes_m`, `camera_samples`, learning rates ...) can be changed with `--set psnr.<field>=...`; the
pose-correction fields are ignored (the protocol freezes the evaluated poses: their learning rates are forced to
0). The three metrics share ONE field fit and rendering when their fit fields (`FIT_FIELDS`: every field of
`NvsConfig` except `device`, `log_every`, `checkpoint_every`) are equal.
"""
import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal, Tuple

from drivepose.nerf.config import NerfConfig


def _f(default: Any, help: str) -> Any:
    """A field with its help text (shown by `drivepose plugins show`; kept through Config inheritance)."""
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata={"help": help})
    return field(default=default, metadata={"help": help})


@dataclass
class NvsConfig(NerfConfig):
    """Neural field fitted with the evaluated poses frozen (LiDAR-supervised, one appearance embedding per camera)
    on one camera frame out of two, scored on the other frames (dynamic-object pixels excluded)."""

    # --- the protocol
    iterations: int = _f(500, "field-fit iterations (the cost: ~0.2 s each on 2 idle CPU cores at 2048 camera rays)")
    holdout_every: int = _f(2, "per camera, one frame out of this many is held out (2 = the paper's one in two)")
    holdout_offset: int = _f(1, "position of the held-out frame in each group (0-based, time order per camera)")
    cameras: Tuple[str, ...] = _f((), "cameras to train on and score; empty = every camera of the pose set")
    min_held_out_images: int = _f(1, "fewer held-out images in the subsequence: the metric is unavailable")
    render_chunk: int = _f(4096, "rays per rendering chunk (memory and cache use only)")
    # --- field defaults that differ from the optimizers': the poses are exact (as far as the metric knows), so
    # the field starts at full resolution sooner and spends its budget on the images.
    camera_rays: int = _f(2048, "camera rays per iteration")
    lidar_rays: int = _f(1024, "LiDAR rays per iteration")
    geometry_warmup: float = _f(0.05, "fraction of the iterations with LiDAR rays only (pins the density first)")
    coarse_to_fine_start: float = _f(0.0, "finer tri-plane levels ramp in from this fraction ...")
    coarse_to_fine_end: float = _f(0.3, "... to this one")
    # --- the evaluated poses are frozen: these are forced to 0 whatever is set
    extrinsic_lr: float = _f(0.0, "ignored: the evaluated poses are frozen")
    extrinsic_lr_final: float = _f(0.0, "ignored: the evaluated poses are frozen")
    trajectory_lr: float = _f(0.0, "ignored: the evaluated poses are frozen")
    trajectory_residual_lr: float = _f(0.0, "ignored: the evaluated poses are frozen")
    stage: Literal["calibration", "trajectory", "both"] = _f("calibration", "ignored (one fit, no pose stages)")

    # how the fit runs, not what it gives: left out of the fit's and the results' cache keys
    # (drivepose.config.execution_fields)
    EXECUTION_FIELDS: ClassVar[tuple[str, ...]] = ("device", "log_every", "checkpoint_every")


@dataclass
class PsnrConfig(NvsConfig):
    """PSNR (dB) of the held-out images rendered by the field: per image over its static pixels, then the mean."""


@dataclass
class SsimConfig(NvsConfig):
    """SSIM (scikit-image `structural_similarity`, Gaussian window sigma 1.5, data range 1) of the held-out images,
    averaged over each image's static pixels, then over the images."""


@dataclass
class LpipsConfig(NvsConfig):
    """LPIPS (the `lpips` package) of the held-out images: its spatial map averaged over each image's static
    pixels, then over the images."""

    lpips_net: Literal["alex", "vgg", "squeeze"] = _f("alex", "LPIPS backbone")
    lpips_pnet_rand: bool = _f(
        False, "randomly initialised backbone (no ImageNet weights needed): checks the plumbing, not a real score")
    lpips_seed: int = _f(0, "seed of the random backbone (lpips_pnet_rand)")


def validate(config: NvsConfig) -> NvsConfig:
    """The shared field checks, then the protocol's own; a `ConfigError` names the field and the fix."""
    from drivepose.errors import ConfigError
    from drivepose.nerf.config import validate as validate_field

    validate_field(config)
    where = f"{type(config).__name__} config"
    for name in ("iterations", "render_chunk", "min_held_out_images"):
        if getattr(config, name) < 1:
            raise ConfigError(f"{name} = {getattr(config, name)}", f"{where}: {name}", "use at least 1")
    if config.holdout_every < 2:
        raise ConfigError(f"holdout_every = {config.holdout_every}", f"{where}: holdout_every",
                          "use 2 or more (2 = one frame in two held out)")
    if not 0 <= config.holdout_offset < config.holdout_every:
        raise ConfigError(f"holdout_offset = {config.holdout_offset}", f"{where}: holdout_offset",
                          f"use 0 .. {config.holdout_every - 1}")
    return config


NON_FIT_FIELDS = NvsConfig.EXECUTION_FIELDS
FIT_FIELDS = tuple(f.name for f in dataclasses.fields(NvsConfig) if f.name not in NON_FIT_FIELDS)

# The optimizers' pose fields that the fit forces to zero (frozen poses), whatever the config says.
FROZEN_POSE_FIELDS = {"extrinsic_lr": 0.0, "extrinsic_lr_final": 0.0, "trajectory_lr": 0.0,
                      "trajectory_residual_lr": 0.0}

__all__ = ["NvsConfig", "PsnrConfig", "SsimConfig", "LpipsConfig", "FIT_FIELDS", "FROZEN_POSE_FIELDS", "validate"]
