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
    demo_overrides = {  # `drivepose demo`: about a seventh of the default budget on the default scene
        "full": ["iterations=200"],
        "quick": ["iterations=60", "camera_rays=1024", "execution.checkpoint_every=30"],
        "test": ["iterations=12", "camera_rays=256", "sampling.camera_samples=8", "field.cell_sizes_m=[1.6, 0.4]",
                 "field.plane_channels=4", "field.hidden=16", "execution.checkpoint_every=0", "execution.log_every=4"],
    }

    @staticmethod
    def runner():
        from .optimizer import run_nerfacto

        return run_nerfacto


__all__ = ["NerfactoOptimizer", "Config"]
