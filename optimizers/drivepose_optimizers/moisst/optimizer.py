"""The MOISST run: the core two-stage run (`drivepose.nerf.stages`) with its default model, one field + sky +
`T_cor` per subsequence that every sensor renders through. The optimizer never reads the `ground_truth` pose set.
"""
from __future__ import annotations

from pathlib import Path

from drivepose.model import PoseSet, Subsequence
from drivepose.nerf.stages import TwoStageRun, run_two_stages
from drivepose.plugin_api import OptimizerResult


class MoisstRun(TwoStageRun):
    method = "moisst"


def run_moisst(config, scene, init: PoseSet, subsequences: list[Subsequence], workdir: Path | None,
               progress) -> OptimizerResult:
    return run_two_stages(MoisstRun, config, scene, init, subsequences, workdir, progress)
