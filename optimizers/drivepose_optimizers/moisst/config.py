"""Configuration of the `moisst` optimizer: the shared neural-field configuration with MOISST's defaults.

MOISST's defaults differ from `NerfConfig`'s in one respect (measured in benchmarks/README.md, "MOISST"): the camera
extrinsics are calibrated by the LiDAR-anchored photometric alignment (`photometric_init` before stage 1,
`photometric_refine` after stage 2 with the refined trajectory) and stay frozen in the neural-field stage 1
(`pose_warmup` = 1.0), which then fits the field and the LiDAR-driven `T_cor` for stage 2. Letting the field move
the extrinsics afterwards made them worse at this CPU budget (docs/moisst.md, "Session 3"): set
`photometric_init=false photometric_refine=false pose_warmup=0.2` for the paper's joint optimisation. And the run
ends with the held-out acceptance test (`acceptance_check`, drivepose/nerf/acceptance.py): the input poses are
returned unless the result explains held-out LiDAR points better (docs/moisst.md, "Session 7"). The refinement also
trains the trajectory (`photometric_refine_trajectory_lr`): cameras and scans move together, a photometric bundle
adjustment on the LiDAR points, pulled towards stage 2's trajectory by the two priors (docs/moisst.md, "Session 11").

No `from __future__ import annotations`: the CLI's `--set` coercion reads the real types.
"""
from dataclasses import dataclass

from drivepose.nerf.config import NerfConfig, as_dict, validate  # noqa: F401  (re-exported for the plugin)


@dataclass
class Config(NerfConfig):
    """MOISST: extrinsics (photometric alignment to the LiDAR, stage 1 field) and trajectory (stage 2)."""

    photometric_init: bool = True
    photometric_refine: bool = True
    pose_warmup: float = 1.0  # the field does not move the extrinsics in stage 1 (see the module docstring)
    photometric_refine_trajectory_lr: float = 0.05  # the refinement moves the trajectory too (module docstring)
    photometric_refine_trajectory_prior: float = 0.1
    photometric_refine_trajectory_rotation_prior: float = 0.1
    acceptance_check: bool = True  # return the input poses unless the result beats them on held-out LiDAR points
