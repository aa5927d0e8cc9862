"""Configuration of the `soac` optimizer: MOISST's configuration (its defaults included) plus SOAC's overlap settings.

SOAC runs MOISST's schedule (drivepose_optimizers.moisst.config): the photometric alignment of the cameras to the
LiDAR before stage 1 and after stage 2 (the refinement also moves the trajectory), the extrinsics frozen in the
field stage 1, the held-out acceptance test at the end. What differs is the model of a subsequence: one field per
camera, the other cameras registered to it where they overlap (model.py). Measured against SOAC's former default,
the paper's field-only schedule, in benchmarks/README.md ("The four optimizers on `default`, current defaults"):
from 5° / 50 cm the field-only SOAC left 0.7-5.3° / 22-41 cm (3 seeds), this schedule 0.04-0.12° / 1.3-2.4 cm.
The paper's schedule is
`photometric_init=false photometric_refine=false pose_warmup=0.2 acceptance_check=false`.

No `from __future__ import annotations`: the CLI's `--set` coercion reads the real types.
"""
from dataclasses import dataclass

from drivepose.errors import ConfigError
from drivepose.nerf.config import as_dict  # noqa: F401  (re-exported for the plugin)
from drivepose.nerf.config import validate as validate_nerf

from ..moisst.config import Config as MoisstConfig


@dataclass
class Config(MoisstConfig):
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
