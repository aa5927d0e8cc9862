"""SOAC (Herau et al., CVPR 2024): one neural field per camera; every other sensor is registered against a camera's
field only where their views overlap, LiDAR supervises every field's geometry.

Registered as the `soac` entry point of `drivepose.optimizers`. Importing this module is cheap: torch and the
neural-field machinery are imported when `run` is called. See docs/optimizers.md (SOAC) for the model.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar, Sequence

from .config import Config


class SoacOptimizer:
    name: ClassVar[str] = "soac"
    requires: ClassVar[dict[str, str]] = {"torch": "nerf"}
    Config: ClassVar[type] = Config

    def __init__(self, config: Config | None = None):
        from .config import validate

        self.config = validate(config or Config())

    def run(self, scene: Any, init: Any, subsequences: Sequence[Any], workdir: Path | None, progress: Any):
        """Refine `init` on `subsequences` of `scene`; checkpoints go to `workdir` (a rerun resumes)."""
        from .optimizer import run_soac

        return run_soac(self.config, scene, init, list(subsequences), workdir, progress)


__all__ = ["SoacOptimizer", "Config"]
