"""MOISST (Herau et al.): refine extrinsic calibration, then the trajectory, with neural rendering.

Registered as the `moisst` entry point of `drivepose.optimizers`. Importing this module is cheap: torch and the
neural-field machinery are imported when `run` is called. See docs/moisst.md for the model and its schedules.
"""
from __future__ import annotations

from .._rendering import RenderingOptimizer
from .config import Config, validate


class MoisstOptimizer(RenderingOptimizer):
    """MOISST: one shared neural field; extrinsics (stage 1), then the trajectory (stage 2)."""

    name = "moisst"
    Config = Config
    validate = staticmethod(validate)

    @staticmethod
    def runner():
        from .optimizer import run_moisst

        return run_moisst


__all__ = ["MoisstOptimizer", "Config"]
