"""Configuration of the `soac` optimizer: the shared neural-field configuration plus SOAC's overlap settings.

No `from __future__ import annotations`: the CLI's `--set` coercion reads the real types.
"""
from dataclasses import dataclass

from drivepose.errors import ConfigError
from drivepose.nerf.config import NerfConfig, as_dict  # noqa: F401  (re-exported for the plugin)
from drivepose.nerf.config import validate as validate_nerf


@dataclass
class Config(NerfConfig):
    """SOAC: one field per camera, other sensors registered where they overlap; extrinsics then trajectory."""

    overlap_weight: float = 1.0  # photometric weight of other cameras' rays rendered through a camera's field
    overlap_stride_px: int = 4  # pixel stride of the depth maps that decide which voxels a camera saw
    overlap_tolerance_m: float = 0.4  # a voxel up to this far behind the surface an image saw still counts as seen
    overlap_fields_train: bool = False  # ablation (not SOAC): other cameras' rays also train the field they cross


def validate(config: Config) -> Config:
    validate_nerf(config)

    def check(cond, name, what, fix):
        if not cond:
            raise ConfigError(what, f"{type(config).__name__} config: {name}", fix)

    check(config.overlap_weight >= 0, "overlap_weight", f"overlap_weight = {config.overlap_weight}", "use 0 or more")
    check(config.overlap_stride_px >= 1, "overlap_stride_px", f"overlap_stride_px = {config.overlap_stride_px}",
          "use at least 1")
    check(config.overlap_tolerance_m >= 0, "overlap_tolerance_m",
          f"overlap_tolerance_m = {config.overlap_tolerance_m}", "use 0 or more")
    return config
