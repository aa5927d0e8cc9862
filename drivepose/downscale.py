"""The image downscale factor of a neural-field run (optimizers and NVS metrics), with per-dataset defaults.

The defaults are the image downscale factors of the hyperparameter table of Herau et al., "Pose Optimization for
Autonomous Driving Datasets using Neural Rendering Models" (the paper drivepose reproduces), for images at the
dataset's native size:

| dataset    | native size              | `moisst` (also nerfacto, NVS metrics) | `soac` |
|------------|--------------------------|---------------------------------------|--------|
| kitti360   | 1408 x 376               | 2                                     | 4      |
| nuscenes   | 1600 x 900               | 4                                     | 6      |
| pandaset   | 1920 x 1080              | 4                                     | 6      |
| waymo      | 1920 x 1280, 1920 x 886  | 4                                     | 6      |

A scene's dataset is `source["dataset"]` (the synthetic scenes shaped like a dataset), else `source["adapter"]`
(the dataset adapters). Any other scene (the plain synthetic presets, hand-made scenes) defaults to 1. A scene
whose images are already smaller than native (`source["image_scale"]` < 1, or the convert-time
`source["config"]["downscale"]` of the dataset adapters) gets the paper's factor times that scale, rounded half
up, at least 1: KITTI-360 converted with `--downscale 2` runs MOISST at full size and SOAC at 1/2.

Imports nothing heavy: configs and plugins resolve the factor without torch.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

FAMILIES = ("moisst", "soac")
FAMILY_LABELS = {"moisst": "MOISST", "soac": "SOAC"}

# {method family: {dataset: downscale factor of native-size images}}: Herau et al.'s hyperparameter table
PAPER_DOWNSCALE: dict[str, dict[str, int]] = {
    "moisst": {"kitti360": 2, "nuscenes": 4, "pandaset": 4, "waymo": 4},
    "soac": {"kitti360": 4, "nuscenes": 6, "pandaset": 6, "waymo": 6},
}
DATASET_LABELS = {"kitti360": "KITTI-360", "nuscenes": "nuScenes", "pandaset": "PandaSet", "waymo": "Waymo"}


def scene_source(scene: Any) -> dict[str, Any]:
    """The `source` entry of a scene's `scene.json` (what it was converted from); {} when it has none."""
    meta = getattr(scene, "meta", None) or {}
    source = meta.get("source") if isinstance(meta, Mapping) else None
    return dict(source) if isinstance(source, Mapping) else {}


def scene_dataset(scene_source: Mapping[str, Any]) -> str | None:
    """The dataset a scene comes from or is shaped like: `dataset`, else `adapter`."""
    name = scene_source.get("dataset") or scene_source.get("adapter")
    return str(name) if name else None


def _positive(value: Any, default: float) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        return default
    return x if math.isfinite(x) and x > 0 else default


def stored_image_scale(scene_source: Mapping[str, Any]) -> float:
    """The size of the scene's images relative to the dataset's native size (1 = native): the synthetic
    generator's `image_scale` divided by a convert-time `config.downscale`."""
    scale = _positive(scene_source.get("image_scale"), 1.0)
    config = scene_source.get("config")
    convert = _positive(config.get("downscale"), 1.0) if isinstance(config, Mapping) else 1.0
    return scale / convert


def default_downscale(scene_source: Mapping[str, Any], family: str) -> int:
    """The paper's factor for the scene's dataset and method `family` (`FAMILIES`), scaled by the images' stored
    size (`stored_image_scale`, rounded half up), at least 1; 1 for a dataset without a default."""
    if family not in PAPER_DOWNSCALE:
        raise ValueError(f"unknown downscale family {family!r}: use one of {FAMILIES}")
    paper = PAPER_DOWNSCALE[family].get(scene_dataset(scene_source) or "")
    if paper is None:
        return 1
    return max(1, math.floor(paper * stored_image_scale(scene_source) + 0.5))


@dataclass(frozen=True)
class Downscale:
    """The factor a run loads its images at and where it comes from (the run record and progress log)."""

    factor: int
    reason: str  # "images.downscale = 3", "KITTI-360 default: the paper's MOISST factor", ...

    def describe(self) -> str:
        """One phrase for the progress log: `images at 1/2 (KITTI-360 default: the paper's MOISST factor)`."""
        size = "full size" if self.factor == 1 else f"1/{self.factor}"
        return f"images at {size} ({self.reason})"

    def record(self) -> dict[str, Any]:
        return {"downscale": self.factor, "reason": self.reason}


def resolve_downscale(requested: int | None, scene_source: Mapping[str, Any], family: str) -> Downscale:
    """`requested` (the config's `images.downscale`) when set, else `default_downscale`, with its reason."""
    if requested is not None:
        return Downscale(int(requested), f"images.downscale = {int(requested)}")
    factor = default_downscale(scene_source, family)
    dataset = scene_dataset(scene_source)
    paper = PAPER_DOWNSCALE[family].get(dataset or "")
    if paper is None:
        return Downscale(factor, f"no per-dataset default for a {dataset or 'scene without a source'} scene")
    reason = f"{DATASET_LABELS.get(dataset, dataset)} default: the paper's {FAMILY_LABELS[family]} factor"
    scale = stored_image_scale(scene_source)
    if scale != 1.0:
        reason += f" {paper} on images stored at {scale:.3g} of the native size"
    return Downscale(factor, reason)


def with_downscale(config_values: dict[str, Any], factor: int) -> dict[str, Any]:
    """`config_values` (a config as a dict) with `images.downscale` set to the factor used: checkpoint and cache
    keys hash what a run computed with, not the `None` that stands for the dataset's default."""
    images = config_values.get("images")
    return {**config_values, "images": {**(images if isinstance(images, dict) else {}), "downscale": int(factor)}}


def downscale_rgb(rgb: Any, factor: int) -> Any:
    """(H // f, W // f, C) uint8: the mean of each f x f block of the image cropped to a multiple of f (right and
    bottom); the image as uint8 for f = 1. The pixels `CameraModel.downscaled(f)` describes."""
    import numpy as np

    a = np.asarray(rgb, dtype=np.uint8)
    if factor == 1:
        return a
    h, w = a.shape[0] // factor, a.shape[1] // factor
    blocks = a[: h * factor, : w * factor].reshape(h, factor, w, factor, -1).astype(np.float64)
    return np.round(blocks.mean(axis=(1, 3))).astype(np.uint8)


def downscale_valid(valid: Any, factor: int) -> Any:
    """(H // f, W // f) bool: a block is valid only where all its pixels are (a dynamic pixel taints its block)."""
    h, w = valid.shape[0] // factor, valid.shape[1] // factor
    return valid[: h * factor, : w * factor].reshape(h, factor, w, factor).all(axis=(1, 3))


__all__ = ["FAMILIES", "PAPER_DOWNSCALE", "Downscale", "default_downscale", "downscale_rgb", "downscale_valid",
           "resolve_downscale", "scene_dataset", "scene_source", "stored_image_scale", "with_downscale"]
