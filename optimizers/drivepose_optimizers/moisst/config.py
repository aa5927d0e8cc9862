"""Configuration of the `moisst` optimizer: the shared two-stage configuration (`drivepose.nerf.config.NerfConfig`)
with its defaults, in sections (`drivepose plugins show optimizer moisst` lists every field).

The default schedule: the camera extrinsics are calibrated by the LiDAR-anchored photometric alignment
(`photometric` before stage 1, `refine` after stage 2 with the refined trajectory, which it also moves: cameras and
scans together, a photometric bundle adjustment on the LiDAR points) and stay frozen in the field stage 1
(`schedule.pose_warmup` = 1.0), which fits the field and the LiDAR-driven `T_cor` for stage 2. The run ends with
the held-out acceptance test (`acceptance`): the input poses are returned unless the result explains held-out
LiDAR points better. Why each of these is on: docs/experiments.md. The paper's joint optimisation:
`--set photometric.enabled=false --set refine.enabled=false --set schedule.pose_warmup=0.2
--set acceptance.enabled=false`.

No `from __future__ import annotations`: the CLI's `--set` coercion reads the real types.
"""
from dataclasses import dataclass

from drivepose.nerf.config import NerfConfig, validate

__all__ = ["Config", "validate"]


@dataclass
class Config(NerfConfig):
    """MOISST: one shared field per subsequence; extrinsics (photometric alignment to the LiDAR, stage 1 field),
    then the trajectory (stage 2), refinement and held-out acceptance test."""
