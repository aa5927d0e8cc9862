"""The MOISST run: one shared field per subsequence (`SubsequenceModel`), stage 1 (calibration) then stage 2
(trajectory), checkpoints and the `OptimizerResult`.

The stage orchestration is core (`drivepose.nerf.stages.NerfRun`, shared with `soac`); MOISST is its default
model, one field + sky + `T_cor` per subsequence that every sensor renders through. The optimizer never reads the
`ground_truth` pose set.
"""
from __future__ import annotations

from pathlib import Path

from drivepose.model import PoseSet, Subsequence
from drivepose.nerf.stages import NerfRun, run_two_stages
from drivepose.plugin_api import OptimizerResult


class MoisstRun(NerfRun):
    method = "moisst"


def run_moisst(config, scene, init: PoseSet, subsequences: list[Subsequence], workdir: Path | None,
               progress) -> OptimizerResult:
    return run_two_stages(MoisstRun, config, scene, init, subsequences, workdir, progress)
