"""Checkpoints in the workdir: one file, written atomically (temp file + rename) with `torch.save`.

A checkpoint carries a key (hash of the config, the input poses and the subsequences); one with another key is
ignored, so a changed config never resumes from a stale state.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from drivepose.atomic import atomic_path

from .config import EXECUTION_ONLY_FIELDS

FILENAME = "moisst_checkpoint.pt"


def run_key(config_dict: dict, init, subsequences, scene_name: str) -> str:
    h = hashlib.sha256()
    skip = {"device", *EXECUTION_ONLY_FIELDS}  # do not change the result
    h.update(json.dumps({k: v for k, v in config_dict.items() if k not in skip}, sort_keys=True).encode())
    h.update(scene_name.encode())
    h.update(np.ascontiguousarray(init.trajectory.timestamps_ns).tobytes())
    h.update(np.ascontiguousarray(init.trajectory.T_world_from_x).tobytes())
    for s in sorted(init.extrinsics):
        h.update(s.encode())
        h.update(np.ascontiguousarray(init.extrinsics[s]).tobytes())
    for sub in subsequences:
        h.update(json.dumps(sub.to_dict(), sort_keys=True).encode())
    return h.hexdigest()[:16]


class Checkpointer:
    def __init__(self, workdir: Path | None, key: str):
        self.path = Path(workdir) / FILENAME if workdir is not None else None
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
