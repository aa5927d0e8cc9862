"""The two-stage run of the rendering-based optimizers (`moisst`, `soac`): build one model per subsequence, run
stage 1 (calibration) and stage 2 (trajectory), resume from checkpoints, and assemble the `OptimizerResult`.

Stage 1 optimises the selected subsequences together: each has its own model (field(s) and `T_cor`), and one
`E_cor` (per non-reference sensor) is shared by all of them. Stage 2 freezes `E_cor` and refines each
subsequence's model and `T_cor` on its own; a subsequence that was in stage 1 continues from its stage-1 state
(`warm_start_trajectory`), with every coarse-to-fine level already on; the others start from scratch with the
full schedule. The optimizer never reads the `ground_truth` pose set.

When nothing couples the subsequences in stage 1 either (`E_cor` frozen there, MOISST's default, or one `E_cor`
per subsequence), stage 1 is split (`calibration_split`): each subsequence runs `calibration:<id>` alone, with the
budget it had in the joint stage and random numbers of its own, then its stage 2. So both stages of a
subsequence run in one `subsequence_workers` process, side by side with the others'.

A method plugs in through `NerfRun`: `method` (the name in records, errors, the pose set and the checkpoint file)
and `make_model` (MOISST: one shared `SubsequenceModel`; SOAC: one field per camera). Moved here from the MOISST
plugin so SOAC reuses it (plugins never import each other); MOISST's behaviour is unchanged.
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from drivepose.errors import DriveposeError, OptimizerDivergedError
from drivepose.model import PoseSet, Subsequence
from drivepose.plugin_api import OptimizerResult

from .checkpoint import Checkpointer, run_key
from .data import LidarFilter, SubsequenceData
from .device import resolve_device
from .model import SubsequenceModel, occupancy_of
from .output import SubsequenceCorrection, build_pose_set
from .pose import ExtrinsicCorrection
from .session import peak_memory_mb, run_session, whole_scene_subsequence
from .train import StageRunner, StageSpec


class NamedCheckpointer(Checkpointer):
    """`Checkpointer` writing `<method>_checkpoint.pt`, so two methods sharing a workdir never read each other's."""

    def __init__(self, workdir: Path | None, key: str, method: str):
        super().__init__(workdir, key)
        self.path = Path(workdir) / f"{method}_checkpoint.pt" if workdir is not None else None


def pick_evenly(items: list, n: int) -> list:
    if n <= 0 or n >= len(items):
        return list(items)
    idx = np.unique(np.round(np.linspace(0, len(items) - 1, n)).astype(int))
    return [items[i] for i in idx]


class NerfRun:
    """One optimizer run; subclasses set `method` and may override `make_model` and `extra_record`."""

    method = "nerf"  # overridden by each optimizer

    def __init__(self, config, scene, init: PoseSet, subsequences: list[Subsequence], workdir, progress):
        self.cfg, self.scene, self.init, self.progress = config, scene, init, progress
        self.device = resolve_device(config.device)
        self.subsequences = subsequences or [whole_scene_subsequence(init)]
        self.lidars = [s for s in scene.lidars() if s in init.extrinsics]
        if not self.lidars:
            raise DriveposeError(f"{self.method} needs a LiDAR", f"scene {scene.name}", "use a scene with a LiDAR sensor")
        self.cameras = [s for s in scene.cameras() if s in init.extrinsics]
        self.corrected = [s for s in [*self.cameras, *self.lidars] if s != init.reference_sensor]
        self.config_dict = dataclasses.asdict(config)
        self.checkpointer = NamedCheckpointer(workdir, run_key(self.config_dict, init, self.subsequences, scene.name),
                                             self.method)
        self.models: dict[str, SubsequenceModel] = {}
        groups = len(self.subsequences) if config.per_subsequence_calibration else 1
        self.extrinsic = ExtrinsicCorrection(self.corrected, groups, config.translation_unit_m,
                                             config.rotation_unit_rad).to(self.device)
        self.group_of = {s.id: (i if config.per_subsequence_calibration else 0) for i, s in enumerate(self.subsequences)}
        self.completed: list[str] = []
        self.records: dict[str, Any] = {}
        self.final_trajectories: dict[str, dict] = {}
        self.saved_models: dict[str, dict] = {}
        self.current: dict[str, Any] | None = None

    # --- models --------------------------------------------------------------------------------------------
    def data(self, sub: Subsequence) -> SubsequenceData:
        """Images, masks, LiDAR and initial poses of one subsequence (what its model is built on)."""
        c = self.cfg
        index = [s.id for s in self.subsequences].index(sub.id)
        return SubsequenceData(self.scene, self.init, sub, self.cameras, self.lidars, self.device,
                               LidarFilter(dynamic_margin_m=c.dynamic_margin_m,
                                           max_points_per_scan=c.lidar_max_points_per_scan or None),
                               seed=c.seed + index)

    def model(self, sub: Subsequence) -> SubsequenceModel:
        if sub.id not in self.models:
            c = self.cfg
            index = [s.id for s in self.subsequences].index(sub.id)
            data = self.data(sub)
            torch.manual_seed(c.seed * 1000 + index)  # MLP initialisations
            m = self.make_model(data, seed=c.seed * 1000 + index).to(self.device)
            if sub.id in self.saved_models:
                m.load_state_dict(self.saved_models.pop(sub.id))
            self.models[sub.id] = m
        return self.models[sub.id]

    def make_model(self, data: SubsequenceData, seed: int) -> SubsequenceModel:
        """The learnable state of one subsequence (MOISST: one shared field)."""
        return SubsequenceModel(data, self.cfg, seed=seed)

    def extra_record(self) -> dict[str, Any]:
        """Method-specific entries of the record (e.g. SOAC's overlap matrix)."""
        return {}

    def worker_state(self, sub_id: str) -> Any:
        """What a stage-2 worker process hands back besides the record and T_cor (SOAC: its ray counters)."""
        return None

    def absorb_worker_state(self, sub_id: str, state: Any) -> None:
        """Take in `worker_state` of a subsequence whose stage 2 ran in a worker process."""

    # --- checkpoints ---------------------------------------------------------------------------------------
    def save(self, runner: StageRunner | None = None) -> None:
        models = {k: {n: t.detach().cpu() for n, t in m.state_dict().items()} for k, m in self.models.items()}
        models.update({k: v for k, v in self.saved_models.items() if k not in models})
        self.checkpointer.save({
            "completed": list(self.completed), "records": self.records, "models": models,
            "extrinsic": {n: t.detach().cpu() for n, t in self.extrinsic.state_dict().items()},
            "final_trajectories": self.final_trajectories,
            "current": None if runner is None else {"stage": runner.spec.name, "runner": runner.state_dict()},
        })

    def restore(self) -> bool:
        state = self.checkpointer.load()
        if state is None:
            return False
        self.completed = list(state["completed"])
        self.records = state["records"]
        self.saved_models = dict(state["models"])
        self.extrinsic.load_state_dict(state["extrinsic"])
        self.final_trajectories = state["final_trajectories"]
        self.current = state["current"]
        self.progress.log(f"{self.method}: resuming from {self.checkpointer.path} (done: {self.completed or 'nothing'})")
        return True

    # --- stages --------------------------------------------------------------------------------------------
    def _finish(self, name: str, wall_s: float, **record) -> None:
        """Mark stage `name` done with its record, its wall time and when it finished (the error-vs-time curve of
        stages that ran side by side in workers reads it)."""
        self.completed.append(name)
        self.records[name] = {**record, "wall_s": round(wall_s, 2), "finished_unix": round(time.time(), 2)}

    def run_stage(self, spec: StageSpec) -> None:
        if spec.name in self.completed:
            return
        spec.method = self.method
        runner = StageRunner(spec, self.extrinsic, self.cfg, self.device)
        if self.current is not None and self.current["stage"] == spec.name:
            runner.load_state_dict(self.current["runner"])
        self.current = None
        runner.run(self.progress, save=self.save)
        self._finish(spec.name, runner.elapsed_s, iterations=spec.iterations,
                     subsequences=[m.data.subsequence.id for m in spec.models], log=spec.log)
        for m in spec.models:
            self.final_trajectories[m.data.subsequence.id] = {
                n: t.detach().cpu() for n, t in m.trajectory.state_dict().items()}
        self.save()

    def photometric_stage(self, name: str = "photometric") -> None:
        """Camera extrinsics aligned to the LiDAR points' colours, no field (drivepose/nerf/photometric.py).

        `photometric` (stage 0, `photometric_init`): with the initial trajectory, before stage 1.
        `photometric_refine` (`photometric_refine`): after stage 2, with every subsequence's refined T_cor applied
        to its cameras and scans: the drift and jitter of the initial trajectory bias stage 0's colour comparison.
        """
        from .photometric import PhotometricProblem, PhotometricSettings, align_extrinsics

        c = self.cfg
        refine = name == "photometric_refine"
        flag = "photometric_refine" if refine else "photometric_init"
        if not getattr(c, flag) or name in self.completed or not self.cameras:
            return
        subs = self.calibration_subsequences()
        if refine:
            subs = [s for s in subs if s.id in self.final_trajectories]
        settings = PhotometricSettings(solver=c.photometric_solver, iterations=c.photometric_iterations,
                                       blur_px=tuple(c.photometric_refine_blur_px if refine
                                                     else c.photometric_blur_px),
                                       lr=c.photometric_lr * (c.photometric_refine_lr_scale if refine else 1.0),
                                       max_points=(c.photometric_refine_points or c.photometric_points) if refine
                                       else c.photometric_points,
                                       trajectory_lr=c.photometric_refine_trajectory_lr if refine else 0.0,
                                       trajectory_prior=c.photometric_refine_trajectory_prior,
                                       trajectory_rotation_prior=c.photometric_refine_trajectory_rotation_prior)
        start = time.perf_counter()
        problems = []
        for i, s in enumerate(subs):
            if refine:  # stage 2 dropped the models: only the data and its occupancy are needed, not the fields
                data = self.data(s)
                occupancy = occupancy_of(data, c)
                trajectory = _trajectory_module(self.final_trajectories[s.id], c).to(self.device)
            else:  # stage 1 builds on the same models
                model = self.model(s)
                data, occupancy, trajectory = model.data, model.occupancy, None
            problems.append(PhotometricProblem(data, occupancy, settings, seed=c.seed + i, trajectory=trajectory))
        with self.progress.task(f"{self.method} {name.replace('_', ' ')}", total=settings.iterations) as task:
            log = align_extrinsics(problems, [self.group_of[s.id] for s in subs], self.extrinsic, self.cameras,
                                   settings, task)
        if not bool(torch.isfinite(self.extrinsic.params).all()):
            raise OptimizerDivergedError(f"{self.method}: the photometric alignment gave non-finite extrinsics",
                                         f"stage {name}", f"set {flag}=false")
        for s, pb in zip(subs, problems):  # a trajectory the refinement moved replaces stage 2's
            if pb.trajectory is not None:
                if not bool(torch.isfinite(pb.trajectory.residuals).all()):
                    raise OptimizerDivergedError(f"{self.method}: the photometric refinement gave a non-finite "
                                                 f"trajectory for subsequence {s.id}", f"stage {name}",
                                                 "set photometric_refine_trajectory_lr=0")
                self.final_trajectories[s.id] = {n: t.detach().cpu() for n, t in pb.trajectory.state_dict().items()}
        self._finish(name, time.perf_counter() - start, iterations=settings.iterations,
                     subsequences=[s.id for s in subs], log=log)
        self.save()

    def acceptance_stage(self) -> None:
        """The held-out acceptance test (drivepose/nerf/acceptance.py, `acceptance_check`): the result's poses against
        the input's on LiDAR points neither photometric stage drew; `result` returns the input poses if it fails."""
        from .acceptance import Draw, block_z, holdout_gains, used_rows
        from .photometric import PhotometricSettings

        c = self.cfg
        if not c.acceptance_check or "acceptance" in self.completed or not self.cameras:
            return
        apply_trajectory = c.stage != "calibration"
        subs = self.calibration_subsequences()
        refined = [s for s in subs if s.id in self.final_trajectories]  # the refinement's subsequences, its order
        settings = PhotometricSettings(blur_px=(float(c.photometric_refine_blur_px[-1]),), max_points=c.acceptance_points)
        start = time.perf_counter()
        gains, blocks, per_sub = [], [], {}
        with self.progress.task(f"{self.method} acceptance test", total=len(subs)) as task:
            for i, s in enumerate(subs):
                data = self.data(s)
                state = self.final_trajectories.get(s.id) if apply_trajectory else None
                trajectory = _trajectory_module(state, c).to(self.device) if state is not None else None
                draws = []  # what stage 0 and the refinement drew (their seeds: c.seed + index in their lists)
                if c.photometric_init and c.stage != "trajectory":
                    draws.append(Draw(None, c.photometric_points, c.seed + i))
                if c.photometric_refine and s in refined and apply_trajectory:
                    draws.append(Draw(trajectory, c.photometric_refine_points or c.photometric_points,
                                      c.seed + refined.index(s)))
                g, scans = holdout_gains(data, occupancy_of(data, c), self.extrinsic, self.group_of[s.id], trajectory,
                                         settings, seed=c.seed + 7919 + i, exclude_rows=used_rows(data, settings, draws))
                mean, z, n = block_z(g, scans)
                per_sub[s.id] = {"points": int(len(g)), "scans": n, "mean_gain": round(mean, 5), "z": round(z, 2)}
                gains.append(g)
                blocks.append(scans + 100_000 * i)  # one block per (subsequence, scan)
                task.advance(1, z=round(z, 2))
        mean, z, n = block_z(np.concatenate(gains), np.concatenate(blocks))
        accepted = n < 2 or z >= c.acceptance_min_z  # nothing to test on: keep the result
        self._finish("acceptance", time.perf_counter() - start, accepted=bool(accepted), z=round(z, 2),
                     min_z=c.acceptance_min_z, mean_gain=round(mean, 5), scans=n, subsequences=per_sub, tested=n >= 2,
                     result_corrections=self.extrinsic.magnitudes())
        if not accepted:
            self.progress.log(f"{self.method}: the result does not explain held-out LiDAR points better than the input "
                              f"poses (z = {z:.2f} < acceptance_min_z = {c.acceptance_min_z}): returning the input "
                              "poses unchanged; set acceptance_check=false to keep the result anyway")
        self.save()

    def calibration_subsequences(self) -> list[Subsequence]:
        return pick_evenly(self.subsequences, self.cfg.calibration_subsequences)

    @property
    def split_calibration(self) -> bool:
        """Whether stage 1 runs per subsequence: `calibration_split` and nothing couples the subsequences there
        (E_cor frozen in every round, or one E_cor group per subsequence)."""
        c = self.cfg
        frozen = c.pose_warmup >= 1.0 and (c.calibration_rounds <= 1 or c.later_pose_warmup >= 1.0)
        return c.calibration_split and c.stage in ("calibration", "both") and \
            (frozen or c.per_subsequence_calibration)

    def calibration_stage(self) -> None:
        """Stage 1 of all its subsequences together (a split stage 1 runs in `subsequence_stage` instead)."""
        if self.split_calibration:
            return
        subs = self.calibration_subsequences()
        self.run_stage(self._calibration_spec("calibration", subs, self.cfg.camera_rays, self.cfg.lidar_rays))

    def _calibration_spec(self, name: str, subs: list[Subsequence], camera_rays: int, lidar_rays: int) -> StageSpec:
        c = self.cfg
        return StageSpec(name, [self.model(s) for s in subs], [self.group_of[s.id] for s in subs],
                         c.calibration_iterations, calibrate=True, seed=c.seed, pose_warmup=c.pose_warmup,
                         trajectory_start=c.trajectory_start,
                         coarse_to_fine=(c.coarse_to_fine_start, c.coarse_to_fine_end),
                         frequencies=(c.frequency_start, c.frequency_end),
                         trajectory_from_cameras=c.calibration_trajectory_from_cameras,
                         camera_rays=camera_rays, lidar_rays=lidar_rays, geometry_warmup=c.geometry_warmup)

    def calibrated(self, sub_id: str) -> bool:
        """Whether stage 1 (joint or split) has finished on this subsequence."""
        if f"calibration:{sub_id}" in self.completed:
            return True
        return "calibration" in self.completed and sub_id in self.records["calibration"]["subsequences"]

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
            self.run_stage(self._calibration_spec(f"calibration:{sub.id}", [sub], max(1, self.cfg.camera_rays // k),
                                                  max(1, self.cfg.lidar_rays // k)))
        if f"trajectory:{sub.id}" in names:
            self.trajectory_stage(sub)
        if self.cfg.stage != "calibration":
            self._drop_model(sub.id)

    def _drop_model(self, sub_id: str) -> None:
        """Keep memory bounded on long scenes: a subsequence done with its field stages only needs its T_cor."""
        self.models.pop(sub_id, None)
        self.saved_models.pop(sub_id, None)

    def trajectory_stage(self, sub: Subsequence) -> None:
        c = self.cfg
        name = f"trajectory:{sub.id}"
        if name in self.completed:
            return
        # warm only from a fitted field: a stage 1 whose field was dropped (not kept in a checkpoint) starts cold
        has_field = sub.id in self.models or sub.id in self.saved_models
        warm = c.warm_start_trajectory and self.calibrated(sub.id) and has_field
        resuming = self.current is not None and self.current["stage"] == name
        if not warm and not resuming:  # start from scratch: drop any stage-1 state of this subsequence
            self._drop_model(sub.id)
        model = self.model(sub)
        if warm:  # the field is fitted: every level and band on, T_cor trains from the first iteration
            spec = StageSpec(name, [model], [self.group_of[sub.id]], c.trajectory_iterations, calibrate=False,
                             seed=c.seed, pose_warmup=1.0, trajectory_start=0.0, coarse_to_fine=(0.0, 0.0),
                             frequencies=(0.0, 0.0), camera_rays=c.trajectory_camera_rays,
                             lidar_rays=c.trajectory_lidar_rays, field_lr_scale=c.field_lr_final_ratio)
        else:
            spec = StageSpec(name, [model], [self.group_of[sub.id]], c.trajectory_iterations_cold, calibrate=False,
                             seed=c.seed, pose_warmup=1.0, trajectory_start=c.trajectory_start,
                             coarse_to_fine=(c.coarse_to_fine_start, c.coarse_to_fine_end),
                             frequencies=(c.frequency_start, c.frequency_end),
                             camera_rays=c.trajectory_camera_rays, lidar_rays=c.trajectory_lidar_rays,
                             geometry_warmup=c.geometry_warmup)
        self.run_stage(spec)

    def subsequence_stages(self) -> None:
        """`subsequence_stage` of every subsequence with a stage not done yet: here, one after the other, or in
        `subsequence_workers` spawned processes (nothing couples the subsequences in these stages). A worker runs
        exactly what this process would (its random numbers are seeded per stage and iteration), with one torch
        thread per core it gets; the parent checkpoints after each finished subsequence (an interrupted
        subsequence restarts its unfinished stages)."""
        pending = [s for s in self.subsequences
                   if any(n not in self.completed for n in self.subsequence_stage_names(s))]
        workers = self._subsequence_workers(len(pending))
        if workers <= 1:
            for sub in pending:
                self.subsequence_stage(sub)
            return
        from drivepose.bench.executors import ProcessExecutor

        jobs = [self._subsequence_job(sub) for sub in pending]
        self.current = None  # handed to its job
        for job in jobs:  # an untrained model (stage 0 built it) is rebuilt in its worker: free it here
            if job.model_state is None:
                self.models.pop(job.subsequence.id, None)
        with ProcessExecutor(workers, progress=self.progress) as executor:
            for job, (records, trajectory, extrinsic, extra, model) in executor.map(run_subsequence_job, jobs):
                sub_id = job.subsequence.id
                self.completed += list(records)
                self.records.update(records)
                self.final_trajectories[sub_id] = trajectory
                if self.cfg.per_subsequence_calibration:  # its own E_cor row: the only one its stage 1 moved
                    group = self.group_of[sub_id]
                    with torch.no_grad():
                        self.extrinsic.params[group] = extrinsic["params"][group].to(self.device)
                self.absorb_worker_state(sub_id, extra)
                self._drop_model(sub_id)
                if model is not None:  # the worker kept its field (stage 2 still to come)
                    self.saved_models[sub_id] = model
                self.save()
        # the records in subsequence order (they arrived in the order the workers finished)
        order = [n for s in self.subsequences for n in self.subsequence_stage_names(s) if n in self.records]
        self.records = {**{n: r for n, r in self.records.items() if n not in order},
                        **{n: self.records[n] for n in order}}

    def _subsequence_workers(self, pending: int) -> int:
        n = self.cfg.subsequence_workers
        if n == 0:  # auto: one process per torch thread this process may use (1 inside a bench worker or with
            # OMP_NUM_THREADS=1); a GPU is shared better by one process
            n = 1 if self.device.type == "cuda" else torch.get_num_threads()
        return max(1, min(n, pending))

    def _subsequence_job(self, sub: Subsequence) -> "SubsequenceJob":
        names = self.subsequence_stage_names(sub)
        current = self.current if self.current is not None and self.current["stage"] in names else None
        if sub.id in self.saved_models:  # from the checkpoint
            state = self.saved_models[sub.id]
        elif sub.id in self.models and (self.calibrated(sub.id) or current is not None):  # trained here
            state = {n: t.detach().cpu() for n, t in self.models[sub.id].state_dict().items()}
        else:  # untrained (e.g. stage 0 built it): the worker builds the same one from the seed
            state = None
        calibration = self.records["calibration"]["subsequences"] if "calibration" in self.completed else None
        return SubsequenceJob(type(self), self.cfg, str(self.scene.path), self.init, self.subsequences, sub,
                              {n: t.detach().cpu() for n, t in self.extrinsic.state_dict().items()}, state,
                              [n for n in self.completed if n == "calibration" or n in names], calibration, current)

    # --- result --------------------------------------------------------------------------------------------
    def result(self, wall_s: float) -> OptimizerResult:
        c = self.cfg
        groups = self.extrinsic.groups
        twists = (self.extrinsic.params.detach().cpu().double() * self.extrinsic.units.cpu().double()).numpy()
        accepted = self.records.get("acceptance", {}).get("accepted", True)
        if not accepted:  # the held-out test failed: no correction at all, the input poses
            twists = np.zeros_like(twists)
        if groups == 1:
            ext = {s: twists[0, i] for i, s in enumerate(self.corrected)}
        else:  # per-subsequence calibration: the written extrinsic is the per-component median
            ext = {s: np.median(twists[:, i], axis=0) for i, s in enumerate(self.corrected)}
        corrections = []
        apply_trajectory = c.stage != "calibration"
        for k, sub in enumerate(self.subsequences):
            state = self.final_trajectories.get(sub.id)
            if state is None or not accepted:
                continue
            module = _trajectory_module(state, c)
            t0, t1 = _time_span(self.init, sub)

            def twist_fn(tau, module=module):
                with torch.no_grad():
                    return module.twists(torch.as_tensor(tau, dtype=torch.float32)).double().numpy()

            per_sub = {s: twists[self.group_of[sub.id], i] for i, s in enumerate(self.corrected)} \
                if groups > 1 else None
            corrections.append(SubsequenceCorrection(sub, t0, t1, twist_fn, per_sub))
        camera_frames = {cam: self.scene.frames(cam).timestamps_ns for cam in self.cameras}
        metadata = {"method": self.method, "init": self.init.name, "stage": c.stage, "seed": c.seed,
                    "device": str(self.device), "accepted": bool(accepted)}
        pose_set = build_pose_set(self.init, self.method, corrections, ext, c.edge_blend_s, camera_frames,
                                  apply_trajectory, metadata)
        record = {
            "method": self.method, "config": self.config_dict, "device": str(self.device),
            "torch": torch.__version__, "wall_time_s": round(wall_s, 2),
            "peak_memory_mb": round(peak_memory_mb(self.device), 1),
            "stages": self.records,
            "extrinsic_corrections": {s: {"rot_deg": float(np.degrees(np.linalg.norm(v[3:]))),
                                          "trans_cm": float(100 * np.linalg.norm(v[:3])),
                                          "twist_m_rad": [float(x) for x in v]} for s, v in ext.items()},
            "per_subsequence_extrinsics": ({sub.id: {s: [float(x) for x in twists[self.group_of[sub.id], i]]
                                                     for i, s in enumerate(self.corrected)}
                                            for sub in self.subsequences} if groups > 1 else None),
            "subsequences": [s.id for s in self.subsequences],
            **self.extra_record(),
        }
        return OptimizerResult(pose_set, record)


def _time_span(init: PoseSet, sub: Subsequence) -> tuple[int, int]:
    """The same time normalisation as `SubsequenceData` (subsequence bounds widened to its knots)."""
    ts = init.trajectory.timestamps_ns
    idx = np.nonzero(sub.contains(ts))[0]
    if len(idx) < 2:
        lo = max(0, int(np.searchsorted(ts, sub.start_ns)) - 1)
        idx = np.arange(lo, min(len(ts), lo + 2))
    return int(min(sub.start_ns, ts[idx[0]])), int(max(sub.end_ns, ts[idx[-1]]))


def _trajectory_module(state: dict, c):
    from .pose import TrajectoryCorrection

    module = TrajectoryCorrection(state["knots"].numpy(), c.trajectory_frequencies, c.trajectory_hidden,
                                  c.trajectory_layers, c.translation_unit_m, c.trajectory_rotation_unit_rad,
                                  c.trajectory_residuals)
    module.load_state_dict(state)
    return module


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


def run_subsequence_job(job: SubsequenceJob) -> tuple[dict[str, Any], dict[str, torch.Tensor], dict, Any,
                                                     dict | None]:
    """`subsequence_stage` of one subsequence in a worker process: (the records of the stages it ran, its final
    T_cor state, its E_cor state, `worker_state`, its model state if `subsequence_stage` kept it)."""
    from drivepose.bench.relay import current_progress
    from drivepose.format.v1 import open_scene

    run = job.run_class(job.config, open_scene(job.scene_path), job.init, job.subsequences, None, current_progress())
    run.extrinsic.load_state_dict({n: t.to(run.device) for n, t in job.extrinsic.items()})
    run.completed = list(job.completed)
    if job.calibration is not None:  # what `calibrated` reads
        run.records = {"calibration": {"subsequences": list(job.calibration)}}
    run.current = job.current
    sub_id = job.subsequence.id
    if job.model_state is not None:
        run.saved_models[sub_id] = job.model_state
    with run_session(run, job.config):  # seeds and deterministic mode as in the parent (no workdir: nothing restored)
        run.subsequence_stage(job.subsequence)
    records = {n: run.records[n] for n in run.completed if n not in job.completed}
    extrinsic = {n: t.detach().cpu() for n, t in run.extrinsic.state_dict().items()}
    model = run.models.get(sub_id)
    model_state = None if model is None else {n: t.detach().cpu() for n, t in model.state_dict().items()}
    return records, run.final_trajectories[sub_id], extrinsic, run.worker_state(sub_id), model_state


def run_two_stages(run_class: type[NerfRun], config, scene, init: PoseSet, subsequences: list[Subsequence],
                   workdir: Path | None, progress) -> OptimizerResult:
    """Stage 1 then stage 2 (as `config.stage` asks) with `run_class`, resuming from its checkpoint."""
    start = time.perf_counter()
    run = run_class(config, scene, init, subsequences, workdir, progress)
    with run_session(run, config):
        if config.stage in ("calibration", "both"):
            run.photometric_stage()
            run.calibration_stage()  # joint; a split stage 1 runs in subsequence_stages
        run.subsequence_stages()
        if config.stage in ("trajectory", "both"):
            run.photometric_stage("photometric_refine")
        run.acceptance_stage()
        return run.result(time.perf_counter() - start)
