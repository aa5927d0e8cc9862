"""The two-stage run of the rendering-based optimizers (`moisst`, `soac`, or a third-party method): build one model
per subsequence, run the stages `NerfConfig` asks for, resume from checkpoints, and return the `OptimizerResult`.

```
run_two_stages(MyRun, config, scene, init, subsequences, workdir, progress)
    photometric          stage 0: camera extrinsics aligned to the LiDAR points' colours (photometric.enabled)
    calibration          stage 1: the subsequences' fields and the shared E_cor (joint), or
    calibration:<id>       one subsequence at a time when nothing couples them (calibration.split)
    trajectory:<id>      stage 2: each subsequence's field and T_cor on its own, E_cor frozen
    photometric_refine   stage 0 again with the refined trajectory, which it also moves (refine.enabled)
    acceptance           the held-out test: keep the result only if it beats the input (acceptance.enabled)
```
Stage 1 optimises the selected subsequences together: each has its own model (field(s) and `T_cor`), and one
`E_cor` (per non-reference sensor) is shared by all of them. Stage 2 freezes `E_cor` and refines each
subsequence's model and `T_cor` on its own; a subsequence that was in stage 1 continues from its stage-1 state
(`trajectory.warm_start`), with every coarse-to-fine level already on; the others start from scratch with the full
schedule. The per-subsequence stages can run in worker processes (`drivepose.nerf.workers`). The optimizer never
reads the `ground_truth` pose set.

A method plugs in by subclassing `TwoStageRun`: `method` (the name in records, errors, the pose set and the
checkpoint file), `downscale_family` (whose per-dataset image downscale `images.downscale` = null picks:
`drivepose.downscale`) and `make_model` (one shared `SubsequenceModel` by default; SOAC: one field per camera), and
optionally `extra_record`, `worker_state` and `absorb_worker_state`. Checkpoints: `drivepose.nerf.run_state`;
the result: `drivepose.nerf.result`.
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from drivepose.downscale import resolve_downscale, scene_source
from drivepose.errors import DriveposeError, OptimizerDivergedError
from drivepose.model import PoseSet, Subsequence
from drivepose.plugin_api import OptimizerResult

from .checkpoint import Checkpointer, checkpoint_filename, run_key
from .data import LidarFilter, SubsequenceData
from .device import resolve_device
from .model import SubsequenceModel, occupancy_of
from .pose import ExtrinsicCorrection
from .result import run_result, trajectory_module
from .run_state import RunState, cpu_state, load_checkpoint, save_checkpoint
from .session import run_session, whole_scene_subsequence
from .train import StageRunner, StageSpec


def calibrates_time(setting: str, scene) -> bool:
    """Whether a run calibrates the cameras' time offsets (`pose.time_offsets`): `auto` does unless the scene
    promises synchronised timestamps (`time_synchronised` in its metadata)."""
    if setting == "auto":
        return not bool(scene.metadata.get("time_synchronised", False))
    return setting == "on"


def pick_evenly(items: list, n: int) -> list:
    """`n` items spread evenly over `items` (all of them for n <= 0)."""
    if n <= 0 or n >= len(items):
        return list(items)
    idx = np.unique(np.round(np.linspace(0, len(items) - 1, n)).astype(int))
    return [items[i] for i in idx]


class TwoStageRun:
    """One optimizer run; subclasses set `method` and may override `make_model` and the record hooks."""

    method = "nerf"  # overridden by each optimizer
    downscale_family = "moisst"  # the column of drivepose.downscale's table the image downscale default comes from

    def __init__(self, config, scene, init: PoseSet, subsequences: list[Subsequence], workdir, progress):
        self.cfg, self.scene, self.init, self.progress = config, scene, init, progress
        self.device = resolve_device(config.device)
        self.downscale = resolve_downscale(config.images.downscale, scene_source(scene), self.downscale_family)
        self.subsequences = subsequences or [whole_scene_subsequence(init)]
        self.lidars = [s for s in scene.lidars() if s in init.extrinsics]
        if not self.lidars:
            raise DriveposeError(f"{self.method} needs a LiDAR", f"scene {scene.name}",
                                 "use a scene with a LiDAR sensor")
        self.cameras = [s for s in scene.cameras() if s in init.extrinsics]
        self.corrected = [s for s in [*self.cameras, *self.lidars] if s != init.reference_sensor]
        self.config_dict = dataclasses.asdict(config)
        self.checkpointer = Checkpointer(workdir, run_key(config, init, self.subsequences, scene.name,
                                                          self.downscale.factor), checkpoint_filename(self.method))
        self.models: dict[str, SubsequenceModel] = {}
        per_subsequence = config.calibration.per_subsequence
        self.calibrates_time = calibrates_time(config.pose.time_offsets, scene)
        self.extrinsic = ExtrinsicCorrection(self.corrected, len(self.subsequences) if per_subsequence else 1,
                                             config.pose.translation_unit_m, config.pose.rotation_unit_rad,
                                             self.cameras if self.calibrates_time else (), config.pose.time_unit_s
                                             ).to(self.device)
        if self.calibrates_time:
            self.extrinsic.set_time_velocity(self.mean_camera_velocity())
        self.group_of = {s.id: (i if per_subsequence else 0) for i, s in enumerate(self.subsequences)}
        self.state = RunState()

    def mean_camera_velocity(self) -> np.ndarray:
        """(3,) mean rig velocity (m/s, rig frame) at the images of the run's subsequences, on `init`."""
        stamps = np.concatenate([self.scene.frames(cam).timestamps_ns for cam in self.cameras]) \
            if self.cameras else np.zeros(0, np.int64)
        inside = np.zeros(len(stamps), bool)
        for s in self.subsequences:
            inside |= s.contains(stamps)
        if not inside.any():
            return np.zeros(3)
        traj, h = self.init.trajectory, 10_000_000  # a central difference over +-10 ms
        t = np.clip(stamps[inside], traj.start_ns, traj.end_ns)
        T_before, T_now, T_after = (traj.at(t + k * h, "extrapolate") for k in (-1, 0, 1))
        v_rig = np.einsum("nji,nj->ni", T_now[:, :3, :3], T_after[:, :3, 3] - T_before[:, :3, 3]) / (2 * h * 1e-9)
        return v_rig.mean(axis=0)

    # --- what a method overrides ---------------------------------------------------------------------------
    def make_model(self, data: SubsequenceData, seed: int) -> SubsequenceModel:
        """The learnable state of one subsequence (default: one field that every sensor renders through)."""
        return SubsequenceModel(data, self.cfg, seed=seed)

    def extra_record(self) -> dict[str, Any]:
        """Method-specific entries of the record (e.g. SOAC's overlap matrix)."""
        return {}

    def worker_state(self, sub_id: str) -> Any:
        """What a worker process hands back besides the records and T_cor (SOAC: its ray counters)."""
        return None

    def absorb_worker_state(self, sub_id: str, state: Any) -> None:
        """Take in `worker_state` of a subsequence whose stages ran in a worker process."""

    # --- models --------------------------------------------------------------------------------------------
    def data(self, sub: Subsequence) -> SubsequenceData:
        """Images, masks, LiDAR and initial poses of one subsequence (what its model is built on)."""
        c = self.cfg
        index = [s.id for s in self.subsequences].index(sub.id)
        return SubsequenceData(self.scene, self.init, sub, self.cameras, self.lidars, self.device,
                               LidarFilter(dynamic_margin_m=c.sampling.dynamic_margin_m,
                                           max_points_per_scan=c.sampling.lidar_max_points_per_scan or None),
                               seed=c.seed + index, downscale=self.downscale.factor,
                               within_frame=c.pose.within_frame_time,
                               sweep_motion_window_s=c.pose.sweep_motion_window_s)

    def model(self, sub: Subsequence) -> SubsequenceModel:
        """The subsequence's model: built (seeded by its index) and loaded from a saved state on first use."""
        if sub.id not in self.models:
            seed = self.cfg.seed * 1000 + [s.id for s in self.subsequences].index(sub.id)
            data = self.data(sub)
            torch.manual_seed(seed)  # MLP initialisations
            m = self.make_model(data, seed=seed).to(self.device)
            if sub.id in self.state.saved_models:
                m.load_state_dict(self.state.saved_models.pop(sub.id))
            self.models[sub.id] = m
        return self.models[sub.id]

    def drop_model(self, sub_id: str) -> None:
        """Keep memory bounded on long scenes: a subsequence done with its field stages only needs its T_cor."""
        self.models.pop(sub_id, None)
        self.state.saved_models.pop(sub_id, None)

    # --- checkpoints ---------------------------------------------------------------------------------------
    def save(self, runner: StageRunner | None = None) -> None:
        save_checkpoint(self.checkpointer, self.state, self.models, self.extrinsic, runner)

    def restore(self) -> bool:
        state = load_checkpoint(self.checkpointer, self.extrinsic)
        if state is None:
            return False
        self.state = state
        self.progress.log(f"{self.method}: resuming from {self.checkpointer.path} "
                          f"(done: {state.completed or 'nothing'})")
        return True

    # --- field stages --------------------------------------------------------------------------------------
    def run_stage(self, spec: StageSpec) -> None:
        """One field stage (resumed where the checkpoint interrupted it); each model's T_cor is kept after it."""
        if spec.name in self.state.completed:
            return
        spec.method = self.method
        runner = StageRunner(spec, self.extrinsic, self.cfg, self.device)
        if self.state.resumes(spec.name):
            runner.load_state_dict(self.state.current["runner"])
        self.state.current = None
        runner.run(self.progress, save=self.save)
        self.state.finish(spec.name, runner.elapsed_s, iterations=spec.iterations,
                          subsequences=[m.data.subsequence.id for m in spec.models], log=spec.log)
        for m in spec.models:
            self.state.final_trajectories[m.data.subsequence.id] = cpu_state(m.trajectory)
        self.save()

    def calibration_subsequences(self) -> list[Subsequence]:
        return pick_evenly(self.subsequences, self.cfg.calibration.subsequences)

    @property
    def split_calibration(self) -> bool:
        """Whether stage 1 runs per subsequence: `calibration.split` and nothing couples the subsequences there
        (E_cor frozen in every round, or one E_cor group per subsequence)."""
        c = self.cfg
        cal = c.calibration
        frozen = c.schedule.pose_warmup >= 1.0 and (cal.rounds <= 1 or cal.later_pose_warmup >= 1.0)
        return cal.split and c.stage in ("calibration", "both") and (frozen or cal.per_subsequence)

    def calibration_stage(self) -> None:
        """Stage 1 of all its subsequences together (a split stage 1 runs in `subsequence_stage` instead)."""
        if self.split_calibration:
            return
        cal = self.cfg.calibration
        self.run_stage(self._calibration_spec("calibration", self.calibration_subsequences(), cal.camera_rays,
                                              cal.lidar_rays))

    def _calibration_spec(self, name: str, subs: list[Subsequence], camera_rays: int, lidar_rays: int) -> StageSpec:
        c = self.cfg
        cal, sch = c.calibration, c.schedule
        return StageSpec(name, [self.model(s) for s in subs], [self.group_of[s.id] for s in subs], cal.iterations,
                         calibrate=True, seed=c.seed, pose_warmup=sch.pose_warmup,
                         trajectory_start=sch.trajectory_start,
                         coarse_to_fine=(sch.coarse_to_fine_start, sch.coarse_to_fine_end),
                         frequencies=(sch.frequency_start, sch.frequency_end),
                         trajectory_from_cameras=cal.trajectory_from_cameras, camera_rays=camera_rays,
                         lidar_rays=lidar_rays, geometry_warmup=sch.geometry_warmup, rounds=cal.rounds,
                         first_round_fraction=cal.first_round_fraction, later_pose_warmup=cal.later_pose_warmup,
                         later_extrinsic_lr_scale=cal.later_extrinsic_lr_scale)

    def calibrated(self, sub_id: str) -> bool:
        """Whether stage 1 (joint or split) has finished on this subsequence."""
        state = self.state
        if f"calibration:{sub_id}" in state.completed:
            return True
        return "calibration" in state.completed and sub_id in state.records["calibration"]["subsequences"]

    def subsequence_stage_names(self, sub: Subsequence) -> list[str]:
        """The stages `subsequence_stage` runs on this subsequence, in order."""
        names = []
        if self.split_calibration and sub in self.calibration_subsequences():
            names.append(f"calibration:{sub.id}")
        if self.cfg.stage in ("trajectory", "both"):
            names.append(f"trajectory:{sub.id}")
        return names

    def subsequence_stage(self, sub: Subsequence) -> None:
        """The split stage 1 of one subsequence (same iterations and rays per subsequence as the joint stage) and
        its stage 2, as `subsequence_stage_names` lists them; then only its T_cor is kept, unless stage 2 is still
        to come (`stage=calibration`: the checkpoint keeps the field, as the joint stage 1 does, so a later
        `stage=both` run from that checkpoint warm-starts stage 2)."""
        names = self.subsequence_stage_names(sub)
        if f"calibration:{sub.id}" in names:
            k = len(self.calibration_subsequences())  # the joint stage splits its ray budget over k subsequences
            cal = self.cfg.calibration
            self.run_stage(self._calibration_spec(f"calibration:{sub.id}", [sub], max(1, cal.camera_rays // k),
                                                  max(1, cal.lidar_rays // k)))
        if f"trajectory:{sub.id}" in names:
            self.trajectory_stage(sub)
        if self.cfg.stage != "calibration":
            self.drop_model(sub.id)

    def trajectory_stage(self, sub: Subsequence) -> None:
        """Stage 2 of one subsequence: warm from its fitted stage-1 field, else from scratch."""
        c = self.cfg
        name = f"trajectory:{sub.id}"
        if name in self.state.completed:
            return
        # warm only from a fitted field: a stage 1 whose field was dropped (not kept in a checkpoint) starts cold
        has_field = sub.id in self.models or sub.id in self.state.saved_models
        warm = c.trajectory.warm_start and self.calibrated(sub.id) and has_field
        if not warm and not self.state.resumes(name):  # from scratch: drop any stage-1 state of this subsequence
            self.drop_model(sub.id)
        model, traj, sch = self.model(sub), c.trajectory, c.schedule
        common = dict(calibrate=False, seed=c.seed, pose_warmup=1.0, camera_rays=traj.camera_rays,
                      lidar_rays=traj.lidar_rays)
        if warm:  # the field is fitted: every level and band on, T_cor trains from the first iteration
            spec = StageSpec(name, [model], [self.group_of[sub.id]], traj.iterations, trajectory_start=0.0,
                             coarse_to_fine=(0.0, 0.0), frequencies=(0.0, 0.0),
                             field_lr_scale=c.field.lr_final_ratio, **common)
        else:
            spec = StageSpec(name, [model], [self.group_of[sub.id]], traj.iterations_cold,
                             trajectory_start=sch.trajectory_start,
                             coarse_to_fine=(sch.coarse_to_fine_start, sch.coarse_to_fine_end),
                             frequencies=(sch.frequency_start, sch.frequency_end),
                             geometry_warmup=sch.geometry_warmup, **common)
        self.run_stage(spec)

    def subsequence_stages(self) -> None:
        """`subsequence_stage` of every subsequence with a stage not done yet: here, one after the other, or in
        `execution.subsequence_workers` spawned processes (nothing couples the subsequences in these stages)."""
        pending = [s for s in self.subsequences
                   if any(n not in self.state.completed for n in self.subsequence_stage_names(s))]
        workers = self._subsequence_workers(len(pending))
        if workers <= 1:
            for sub in pending:
                self.subsequence_stage(sub)
            return
        from .workers import run_in_workers

        run_in_workers(self, pending, workers)

    def _subsequence_workers(self, pending: int) -> int:
        n = self.cfg.execution.subsequence_workers
        if n == 0:  # auto: one process per torch thread this process may use (1 inside a bench worker or with
            # OMP_NUM_THREADS=1); a GPU is shared better by one process
            n = 1 if self.device.type == "cuda" else torch.get_num_threads()
        return max(1, min(n, pending))

    # --- photometric stages and the acceptance test --------------------------------------------------------
    def photometric_stage(self) -> None:
        """Stage 0 (`photometric.enabled`): the camera extrinsics aligned to the LiDAR points' colours with the
        initial trajectory, on the models stage 1 then trains (drivepose.nerf.photometric)."""
        from .photometric import PhotometricProblem, PhotometricSettings

        if not self.cfg.photometric.enabled or "photometric" in self.state.completed or not self.cameras:
            return
        settings = PhotometricSettings.alignment(self.cfg)
        subs = self.calibration_subsequences()
        problems = []
        for i, s in enumerate(subs):
            model = self.model(s)
            problems.append(PhotometricProblem(model.data, model.occupancy, settings, seed=self.cfg.seed + i))
        self._finish_alignment("photometric", subs, self._align("photometric", subs, problems, settings,
                                                               "set photometric.enabled=false"), settings)

    def refinement_stage(self) -> None:
        """The refinement (`refine.enabled`): stage 0 again after stage 2, with every subsequence's refined T_cor
        applied to its cameras and scans (the drift and jitter of the initial trajectory bias stage 0's colour
        comparison); with `refine.trajectory_lr` > 0 it moves that trajectory too."""
        from .photometric import PhotometricProblem, PhotometricSettings

        name, c = "photometric_refine", self.cfg
        if not c.refine.enabled or name in self.state.completed or not self.cameras:
            return
        settings = PhotometricSettings.refinement(c)
        subs = [s for s in self.calibration_subsequences() if s.id in self.state.final_trajectories]
        problems = []
        for i, s in enumerate(subs):  # stage 2 dropped the models: only the data and its occupancy are needed
            data = self.data(s)
            trajectory = trajectory_module(self.state.final_trajectories[s.id], c).to(self.device)
            problems.append(PhotometricProblem(data, occupancy_of(data, c), settings, seed=c.seed + i,
                                               trajectory=trajectory))
        log = self._align(name, subs, problems, settings, "set refine.enabled=false")
        for s, pb in zip(subs, problems):  # the trajectory the refinement moved replaces stage 2's
            if pb.trajectory is None:  # `refine.trajectory_lr` 0: stage 2's trajectory stays
                continue
            if not bool(torch.isfinite(pb.trajectory.residuals).all()):
                raise OptimizerDivergedError(f"{self.method}: the photometric refinement gave a non-finite "
                                             f"trajectory for subsequence {s.id}", f"stage {name}",
                                             "set refine.trajectory_lr=0")
            self.state.final_trajectories[s.id] = cpu_state(pb.trajectory)
        self._finish_alignment(name, subs, log, settings)

    def _align(self, name: str, subs: list[Subsequence], problems: list, settings, fix: str) -> tuple[list, float]:
        """The photometric alignment of `problems`: (its log, its wall time); non-finite extrinsics raise."""
        from .photometric import align_extrinsics

        start = time.perf_counter()
        with self.progress.task(f"{self.method} {name.replace('_', ' ')}", total=settings.iterations) as task:
            log = align_extrinsics(problems, [self.group_of[s.id] for s in subs], self.extrinsic, self.cameras,
                                   settings, task)
        if not bool(torch.isfinite(self.extrinsic.params).all()):
            raise OptimizerDivergedError(f"{self.method}: the photometric alignment gave non-finite extrinsics",
                                         f"stage {name}", fix)
        return log, time.perf_counter() - start

    def _finish_alignment(self, name: str, subs: list[Subsequence], log_and_wall: tuple[list, float],
                          settings) -> None:
        log, wall_s = log_and_wall
        self.state.finish(name, wall_s, iterations=settings.iterations, subsequences=[s.id for s in subs], log=log)
        self.save()

    def acceptance_stage(self) -> None:
        """The held-out acceptance test (drivepose.nerf.acceptance, `acceptance.enabled`): the result's poses
        against the input's on LiDAR points neither photometric stage drew; the result is the input if it fails."""
        from .acceptance import acceptance_test

        if not self.cfg.acceptance.enabled or "acceptance" in self.state.completed or not self.cameras:
            return
        start = time.perf_counter()
        with self.progress.task(f"{self.method} acceptance test", total=len(self.calibration_subsequences())) as task:
            record = acceptance_test(self, task)
        self.state.finish("acceptance", time.perf_counter() - start, **record)
        if not record["accepted"]:
            self.progress.log(f"{self.method}: the result does not explain held-out LiDAR points better than the input "
                              f"poses (z = {record['z']:.2f} < acceptance.min_z = {record['min_z']}): returning the "
                              "input poses unchanged; set acceptance.enabled=false to keep the result anyway")
        self.save()


def run_two_stages(run_class: type[TwoStageRun], config, scene, init: PoseSet, subsequences: list[Subsequence],
                   workdir: Path | None, progress) -> OptimizerResult:
    """The stages `config.stage` asks for, with `run_class`, resuming from its checkpoint."""
    start = time.perf_counter()
    run = run_class(config, scene, init, subsequences, workdir, progress)
    progress.log(f"{run.method}: {run.downscale.describe()}")
    with run_session(run, config):
        if config.stage in ("calibration", "both"):
            run.photometric_stage()
            run.calibration_stage()  # joint; a split stage 1 runs in subsequence_stages
        run.subsequence_stages()
        if config.stage in ("trajectory", "both"):
            run.refinement_stage()
        run.acceptance_stage()
        result = run_result(run, time.perf_counter() - start)
    result.record["images"] = run.downscale.record()
    return result


__all__ = ["TwoStageRun", "run_two_stages", "pick_evenly"]
