"""The SOAC run: the core two-stage orchestration (`drivepose.nerf.stages`) with SOAC's per-camera model.

Same stages, shared calibration, trajectory correction, checkpoints and outputs as `moisst`; the difference is
the model of each subsequence (`model.SoacModel`: one field per camera, overlap-masked registration) and the
record's `overlap` entry (per subsequence, the fraction of each sensor's surface points each camera saw). The
optimizer never reads the `ground_truth` pose set.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from drivepose.errors import DriveposeError
from drivepose.model import PoseSet, Subsequence
from drivepose.nerf.stages import TwoStageRun, run_two_stages
from drivepose.plugin_api import OptimizerResult


class SoacRun(TwoStageRun):
    method = "soac"
    downscale_family = "soac"  # the paper downscales SOAC's images more than MOISST's (drivepose.downscale)

    def __init__(self, config, scene, init: PoseSet, subsequences: list[Subsequence], workdir, progress):
        super().__init__(config, scene, init, subsequences, workdir, progress)
        if not self.cameras:
            raise DriveposeError("soac needs at least one camera (it builds one field per camera)",
                                 f"scene {scene.name}", "use moisst or kiss-icp for a LiDAR-only scene")
        self.overlaps: dict[str, dict[str, dict[str, float]]] = {}
        self.ray_stats: dict[str, dict[str, int]] = {}

    def make_model(self, data, seed: int):
        from .model import SoacModel

        model = SoacModel(data, self.cfg, seed)  # visibility from data.camera_models: the loaded images
        sub = data.subsequence.id
        if sub not in self.overlaps:
            self.overlaps[sub] = model.overlap()
            self.progress.log(f"soac: subsequence {sub}: overlap (rows: field camera) " + "; ".join(
                f"{c}: " + ", ".join(f"{s} {v:.2f}" for s, v in row.items()) for c, row in self.overlaps[sub].items()))
        self.ray_stats[sub] = model.stats  # live counters, read at the end
        return model

    def worker_state(self, sub_id: str) -> Any:
        # the counts of the stages that ran in the worker alone (a fresh model there), and the overlap matrix
        # (computed where the model was built: only there if this process never built it)
        return {"rays": dict(self.ray_stats.get(sub_id, {})), "overlap": self.overlaps.get(sub_id)}

    def absorb_worker_state(self, sub_id: str, state: Any) -> None:
        state = state or {}
        before = dict(self.ray_stats.get(sub_id, {}))  # the counts of the stages that ran here (a joint stage 1)
        self.ray_stats[sub_id] = {k: before.get(k, 0) + v for k, v in state.get("rays", {}).items()}
        if state.get("overlap") is not None:
            self.overlaps.setdefault(sub_id, state["overlap"])

    def extra_record(self) -> dict[str, Any]:
        return {"overlap": self.overlaps,
                "rays": {sub: dict(stats) for sub, stats in self.ray_stats.items()},
                "overlap_fields_train": bool(self.cfg.overlap.fields_train)}


def run_soac(config, scene, init: PoseSet, subsequences: list[Subsequence], workdir: Path | None,
             progress) -> OptimizerResult:
    return run_two_stages(SoacRun, config, scene, init, subsequences, workdir, progress)
