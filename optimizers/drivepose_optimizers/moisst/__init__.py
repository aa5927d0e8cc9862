"""MOISST (Herau et al.): refine extrinsic calibration, then the trajectory, with neural rendering.

Registered as the `moisst` entry point of `drivepose.optimizers`. Importing this module is cheap: torch and the
neural-field machinery are imported when `run` is called. See docs/moisst.md for the model and its schedules.
"""
from __future__ import annotations

from drivepose.nerf.config import two_stage_demo_overrides

from .._rendering import RenderingOptimizer
from .config import Config, validate


class MoisstOptimizer(RenderingOptimizer):
    """MOISST: one shared neural field; extrinsics (stage 1), then the trajectory (stage 2)."""

    name = "moisst"
    Config = Config
    validate = staticmethod(validate)
    # `drivepose demo`: the field stage does not move the extrinsics (the photometric alignment does), so 200 + 40
    # iterations give the same true error on the default scene as 400 + 80 in three quarters of the time
    demo_overrides = two_stage_demo_overrides(200, 40)

    @staticmethod
    def runner():
        from .optimizer import run_moisst

        return run_moisst


__all__ = ["MoisstOptimizer", "Config"]
