"""MOISST (Herau et al.): refine extrinsic calibration, then the trajectory, with neural rendering.

Registered as the `moisst` entry point of `drivepose.optimizers`. Importing this module is cheap: torch and the
neural-field machinery are imported when `run` is called. See docs/moisst.md for the model and its schedules.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar, Sequence

from .config import Config


class MoisstOptimizer:
    name: ClassVar[str] = "moisst"
    requires: ClassVar[dict[str, str]] = {"torch": "nerf"}
    Config: ClassVar[type] = Config

    def __init__(self, config: Config | None = None):
        from .config import validate

        self.config = validate(config or Config())

    def run(self, scene: Any, init: Any, subsequences: Sequence[Any], workdir: Path | None, progress: Any):
        """Refine `init` on `subsequences` of `scene`; checkpoints go to `workdir` (a rerun resumes)."""
        from .optimizer import run_moisst

        return run_moisst(self.config, scene, init, list(subsequences), workdir, progress)


__all__ = ["MoisstOptimizer", "Config"]
