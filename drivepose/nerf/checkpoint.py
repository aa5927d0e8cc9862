"""Checkpoints in the workdir: one file per method, written atomically (temp file + rename) with `torch.save`.

A checkpoint carries a key (`run_key`: a content hash of the config, the input poses and the subsequences); one
with another key is ignored, so a changed config or input never resumes from a stale state.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from drivepose.atomic import atomic_path
from drivepose.config import result_config_dict
from drivepose.downscale import with_downscale
from drivepose.hashing import content_hash
from drivepose.model import PoseSet, Subsequence


def checkpoint_filename(method: str) -> str:
    """The checkpoint file of an optimizer in its workdir: `<method>_checkpoint.pt`."""
    return f"{method}_checkpoint.pt"


def run_key(config: Any, init: PoseSet, subsequences: list[Subsequence], scene_name: str,
            image_downscale: int | None = None) -> str:
    """The key of a run's checkpoints: the config's result-relevant values, the scene name, the initial pose set's
    content (extrinsics, rig trajectory, sensor trajectories) and the subsequences. The config's `EXECUTION_FIELDS`
    (how a run executes, not what it computes: `drivepose.config.execution_fields`) are left out.
    `image_downscale`: the factor the run loads its images at, hashed in place of the config's
    `images.downscale` (whose null stands for a per-dataset default)."""
    values = result_config_dict(config)
    if image_downscale is not None:
        values = with_downscale(values, image_downscale)
    return content_hash("run", values, scene_name, init, [sub.to_dict() for sub in subsequences])


class Checkpointer:
    """Loads and saves one run's checkpoint `workdir/filename` (no workdir: nothing is kept)."""

    def __init__(self, workdir: Path | None, key: str, filename: str):
        self.path = Path(workdir) / filename if workdir is not None else None
        self.key = key

    def load(self) -> dict[str, Any] | None:
        if self.path is None or not self.path.is_file():
            return None
        try:
            state = torch.load(self.path, map_location="cpu", weights_only=False)
        except Exception:  # noqa: BLE001 - a corrupt checkpoint is discarded, the run starts over
            return None
        return state if isinstance(state, dict) and state.get("key") == self.key else None

    def save(self, state: dict[str, Any]) -> None:
        if self.path is None:
            return
        with atomic_path(self.path) as tmp:
            torch.save({**state, "key": self.key}, tmp)

    def clear(self) -> None:
        if self.path is not None and self.path.exists():
            self.path.unlink()
