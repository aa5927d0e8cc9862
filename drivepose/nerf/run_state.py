"""What a two-stage run has done so far, and the checkpoint that carries it to a rerun.

`RunState` holds the finished stages with their records, each subsequence's final `T_cor` and (until its field
stages are over) its model, and a stage interrupted mid-way. `save_checkpoint` / `load_checkpoint` write and read
it together with the shared `E_cor`, through a `Checkpointer` (one atomic file per method in the workdir).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from .checkpoint import Checkpointer


def cpu_state(module: nn.Module) -> dict[str, torch.Tensor]:
    """A module's state dict, detached and on the CPU (what checkpoints and worker processes carry)."""
    return {n: t.detach().cpu() for n, t in module.state_dict().items()}


@dataclass
class RunState:
    completed: list[str] = field(default_factory=list)  # finished stages, in order
    records: dict[str, Any] = field(default_factory=dict)  # stage name -> its record
    final_trajectories: dict[str, dict] = field(default_factory=dict)  # subsequence -> its latest T_cor state
    saved_models: dict[str, dict] = field(default_factory=dict)  # subsequence -> a model state not yet rebuilt
    current: dict[str, Any] | None = None  # an interrupted stage: {"stage": name, "runner": StageRunner state}

    def finish(self, name: str, wall_s: float, **record: Any) -> None:
        """Mark stage `name` done with its record, its wall time and when it finished (the error-vs-time curve of
        stages that ran side by side in workers reads it)."""
        self.completed.append(name)
        self.records[name] = {**record, "wall_s": round(wall_s, 2), "finished_unix": round(time.time(), 2)}

    def resumes(self, stage: str) -> bool:
        """Whether the checkpoint holds `stage` interrupted mid-way."""
        return self.current is not None and self.current["stage"] == stage


def save_checkpoint(checkpointer: Checkpointer, state: RunState, models: dict[str, nn.Module],
                    extrinsic: nn.Module, runner: Any = None) -> None:
    """Write the run's state, its live models (else their saved states) and `E_cor`; `runner`: the stage running."""
    model_states = {k: cpu_state(m) for k, m in models.items()}
    model_states.update({k: v for k, v in state.saved_models.items() if k not in model_states})
    checkpointer.save({
        "completed": list(state.completed), "records": state.records, "models": model_states,
        "extrinsic": cpu_state(extrinsic), "final_trajectories": state.final_trajectories,
        "current": None if runner is None else {"stage": runner.spec.name, "runner": runner.state_dict()},
    })


def load_checkpoint(checkpointer: Checkpointer, extrinsic: nn.Module) -> RunState | None:
    """The state of a checkpoint with this run's key (its `E_cor` loaded into `extrinsic`), else None."""
    saved = checkpointer.load()
    if saved is None:
        return None
    extrinsic.load_state_dict(saved["extrinsic"])
    return RunState(list(saved["completed"]), saved["records"], saved["final_trajectories"], dict(saved["models"]),
                    saved["current"])


__all__ = ["RunState", "cpu_state", "save_checkpoint", "load_checkpoint"]
