"""Configuration of the `soac` optimizer: the shared two-stage configuration (`drivepose.nerf.config.NerfConfig`,
the same schedule and defaults as `moisst`) plus SOAC's `overlap` section.

What differs from MOISST is the model of a subsequence: one field per camera, the other cameras registered to it
where they overlap (model.py). With `images.downscale` null the images are downscaled by SOAC's column of the
paper's table (`drivepose.downscale`: 4 on KITTI-360, 6 on nuScenes, PandaSet and Waymo). The paper's field-only
schedule: `--set photometric.enabled=false --set refine.enabled=false --set schedule.pose_warmup=0.2
--set acceptance.enabled=false`.

No `from __future__ import annotations`: the CLI's `--set` coercion reads the real types.
"""
from dataclasses import dataclass, field
from typing import ClassVar

from drivepose.nerf.config import RENAMED_KEYS as NERF_RENAMED_KEYS
from drivepose.nerf.config import ConfigChecker, NerfConfig
from drivepose.nerf.config import validate as validate_nerf


@dataclass
class OverlapConfig:
    """How the other cameras are registered through a camera's field."""

    weight: float = 1.0  # photometric weight of other cameras' rays rendered through a camera's field
    stride_px: int = 4  # pixel stride of the depth maps that decide which voxels a camera saw
    tolerance_m: float = 0.4  # a voxel up to this far behind the surface an image saw still counts as seen
    fields_train: bool = False  # ablation (not SOAC): other cameras' rays also train the field they cross


@dataclass
class Config(NerfConfig):
    """SOAC: one field per camera, other sensors registered where they overlap; extrinsics then trajectory."""

    overlap: OverlapConfig = field(default_factory=OverlapConfig)

    RENAMED_KEYS: ClassVar[dict[str, str]] = {
        **NERF_RENAMED_KEYS, "overlap_weight": "overlap.weight", "overlap_stride_px": "overlap.stride_px",
        "overlap_tolerance_m": "overlap.tolerance_m", "overlap_fields_train": "overlap.fields_train"}


def validate(config: Config) -> Config:
    validate_nerf(config)
    check = ConfigChecker(config)
    check.at_least(config.overlap, "overlap.", "weight tolerance_m", 0)
    check.at_least(config.overlap, "overlap.", "stride_px")
    return config
