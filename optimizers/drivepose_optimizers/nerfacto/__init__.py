"""Nerfacto-style baseline (the seed paper's independent baseline): nerfstudio's camera optimizer on drivepose's
field. One 6-vector correction per *image* (translation + rotation vector, applied in the world frame, nerfstudio's
mode SO3xR3), camera RGB only (no LiDAR in the loss), no rig constraint. The output breaks the rig: per-frame camera
poses in `PoseSet.sensor_trajectories`, a derived extrinsic per camera (the mean of the per-frame implied
extrinsics) and its spread over frames in the record. See docs/optimizers.md.

Registered as the `nerfacto` entry point of `drivepose.optimizers`. Importing this module is cheap: torch and the
neural-field machinery are imported when `run` is called.
"""
from __future__ import annotations

from .._rendering import RenderingOptimizer
from .config import Config, validate


class NerfactoOptimizer(RenderingOptimizer):
    """Nerfacto-style baseline: one pose correction per image, cameras only, no rig."""

    name = "nerfacto"
    Config = Config
    validate = staticmethod(validate)

    @staticmethod
    def runner():
        from .optimizer import run_nerfacto

        return run_nerfacto


__all__ = ["NerfactoOptimizer", "Config"]
