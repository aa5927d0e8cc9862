"""Nerfacto-style baseline (the seed paper's independent baseline): nerfstudio's camera optimizer on drivepose's
field. One 6-vector correction per *image* (translation + rotation vector, applied in the world frame, nerfstudio's
mode SO3xR3), camera RGB only (no LiDAR in the loss), no rig constraint. The output breaks the rig: per-frame camera
poses in `PoseSet.sensor_trajectories`, a derived extrinsic per camera (the mean of the per-frame implied
extrinsics) and its spread over frames in the record. See docs/optimizers.md.

Registered as the `nerfacto` entry point of `drivepose.optimizers`. Importing this module is cheap: torch and the
neural-field machinery are imported when `run` is called.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar, Sequence

from .config import Config


class NerfactoOptimizer:
    name: ClassVar[str] = "nerfacto"
    requires: ClassVar[dict[str, str]] = {"torch": "nerf"}
    Config: ClassVar[type] = Config

    def __init__(self, config: Config | None = None):
        from .config import validate

        self.config = validate(config or Config())

    def run(self, scene: Any, init: Any, subsequences: Sequence[Any], workdir: Path | None, progress: Any):
        """Refine every image pose of `init` on `subsequences` of `scene`; checkpoints go to `workdir`."""
        from .optimizer import run_nerfacto

        return run_nerfacto(self.config, scene, init, list(subsequences), workdir, progress)


__all__ = ["NerfactoOptimizer", "Config"]
