"""The per-subsequence stages of a two-stage run in worker processes (`execution.subsequence_workers`).

Nothing couples the subsequences in stage 2 (nor in a split stage 1), so each subsequence's stages can run in a
spawned process of its own. A worker runs exactly what the parent would (its random numbers are seeded per stage
and iteration) and hands back the records, the final `T_cor`, `E_cor` (per-subsequence calibration moves its own
row), the method's `worker_state` and, where stage 2 is still to come, the model.
"""
from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import torch

from drivepose.model import PoseSet, Subsequence

from .run_state import RunState, cpu_state
from .session import run_session

if TYPE_CHECKING:
    from .stages import TwoStageRun


@dataclasses.dataclass
class SubsequenceJob:
    """What a worker process needs to run one subsequence's stages exactly as the parent would."""

    run_class: type
    config: Any
    scene_path: str
    init: PoseSet
    subsequences: list[Subsequence]
    subsequence: Subsequence
    extrinsic: dict[str, torch.Tensor]
    model_state: dict[str, torch.Tensor] | None  # a trained or checkpointed model of it (None: build from the seed)
    completed: list[str]  # the finished stages `subsequence_stage` reads ("calibration" and its own)
    calibration: list[str] | None  # the subsequences a finished joint stage 1 optimised
    current: dict[str, Any] | None  # a checkpointed, unfinished stage of this subsequence

    @property
    def label(self) -> str:
        return f"subsequence {self.subsequence.id}"


def make_job(run: TwoStageRun, sub: Subsequence) -> SubsequenceJob:
    """The job of one subsequence: its model state if it has one worth keeping, and what the parent finished."""
    state = run.state
    names = run.subsequence_stage_names(sub)
    current = state.current if state.current is not None and state.current["stage"] in names else None
    if sub.id in state.saved_models:  # from the checkpoint
        model_state = state.saved_models[sub.id]
    elif sub.id in run.models and (run.calibrated(sub.id) or current is not None):  # trained here
        model_state = cpu_state(run.models[sub.id])
    else:  # untrained (e.g. stage 0 built it): the worker builds the same one from the seed
        model_state = None
    calibration = state.records["calibration"]["subsequences"] if "calibration" in state.completed else None
    return SubsequenceJob(type(run), run.cfg, str(run.scene.path), run.init, run.subsequences, sub,
                          cpu_state(run.extrinsic), model_state,
                          [n for n in state.completed if n == "calibration" or n in names], calibration, current)


def run_subsequence_job(job: SubsequenceJob) -> tuple[dict[str, Any], dict[str, torch.Tensor], dict, Any,
                                                     dict | None]:
    """`subsequence_stage` of one subsequence in a worker process: (the records of the stages it ran, its final
    T_cor state, its E_cor state, `worker_state`, its model state if `subsequence_stage` kept it)."""
    from drivepose.format.v1 import open_scene
    from drivepose.parallel.relay import current_progress

    run = job.run_class(job.config, open_scene(job.scene_path), job.init, job.subsequences, None, current_progress())
    run.extrinsic.load_state_dict({n: t.to(run.device) for n, t in job.extrinsic.items()})
    run.state = RunState(completed=list(job.completed), current=job.current)
    if job.calibration is not None:  # what `calibrated` reads
        run.state.records = {"calibration": {"subsequences": list(job.calibration)}}
    sub_id = job.subsequence.id
    if job.model_state is not None:
        run.state.saved_models[sub_id] = job.model_state
    with run_session(run, job.config):  # seeds and deterministic mode as in the parent (no workdir: nothing restored)
        run.subsequence_stage(job.subsequence)
    records = {n: run.state.records[n] for n in run.state.completed if n not in job.completed}
    model = run.models.get(sub_id)
    return (records, run.state.final_trajectories[sub_id], cpu_state(run.extrinsic), run.worker_state(sub_id),
            None if model is None else cpu_state(model))


def run_in_workers(run: TwoStageRun, pending: list[Subsequence], workers: int) -> None:
    """`subsequence_stage` of each pending subsequence in `workers` processes; the parent takes in each result
    and checkpoints after each finished subsequence (an interrupted subsequence restarts its unfinished stages)."""
    from drivepose.parallel.executors import ProcessExecutor

    state = run.state
    jobs = [make_job(run, sub) for sub in pending]
    state.current = None  # handed to its job
    for job in jobs:  # an untrained model (stage 0 built it) is rebuilt in its worker: free it here
        if job.model_state is None:
            run.models.pop(job.subsequence.id, None)
    with ProcessExecutor(workers, progress=run.progress) as executor:
        for job, (records, trajectory, extrinsic, extra, model) in executor.map(run_subsequence_job, jobs):
            sub_id = job.subsequence.id
            state.completed += list(records)
            state.records.update(records)
            state.final_trajectories[sub_id] = trajectory
            if run.cfg.calibration.per_subsequence:  # its own E_cor row: the only one its stage 1 moved
                group = run.group_of[sub_id]
                with torch.no_grad():
                    run.extrinsic.params[group] = extrinsic["params"][group].to(run.device)
            run.absorb_worker_state(sub_id, extra)
            run.drop_model(sub_id)
            if model is not None:  # the worker kept its field (stage 2 still to come)
                state.saved_models[sub_id] = model
            run.save()
    # the records in subsequence order (they arrived in the order the workers finished)
    order = [n for s in run.subsequences for n in run.subsequence_stage_names(s) if n in state.records]
    state.records = {**{n: r for n, r in state.records.items() if n not in order},
                     **{n: state.records[n] for n in order}}


__all__ = ["SubsequenceJob", "run_subsequence_job", "run_in_workers"]
