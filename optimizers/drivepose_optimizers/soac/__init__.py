"""SOAC (Herau et al., CVPR 2024): one neural field per camera; every other sensor is registered against a camera's
field only where their views overlap, LiDAR supervises every field's geometry.

Registered as the `soac` entry point of `drivepose.optimizers`. Importing this module is cheap: torch and the
neural-field machinery are imported when `run` is called. See docs/optimizers.md (SOAC) for the model.
"""
from __future__ import annotations

from drivepose.nerf.config import two_stage_demo_overrides

from .._rendering import RenderingOptimizer
from .config import Config, validate


class SoacOptimizer(RenderingOptimizer):
    """SOAC: one neural field per camera, other sensors registered where their views overlap."""

    name = "soac"
    Config = Config
    validate = staticmethod(validate)
    demo_overrides = two_stage_demo_overrides(300, 60)  # `drivepose demo`: one field per camera fits slower

    @staticmethod
    def runner():
        from .optimizer import run_soac

        return run_soac


__all__ = ["SoacOptimizer", "Config"]
