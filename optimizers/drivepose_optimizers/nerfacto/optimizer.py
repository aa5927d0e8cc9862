"""The nerfacto run: per subsequence, fit a camera-only field and one pose correction per image, then assemble the
per-image pose set (`output.build_pose_set`) and the record.

Each subsequence is independent (own field, own corrections), processed one after the other so memory stays
bounded. Everything an iteration does is a function of (state, iteration): the random generator is re-seeded
from (seed, subsequence, iteration) and the schedules are functions of the iteration, so resuming from a
checkpoint reproduces an uninterrupted run exactly. The optimizer never reads the `ground_truth` pose set, nor
any LiDAR point (the LiDAR is loaded by `SubsequenceData` only because the reference sensor defines its frame).
"""
from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from drivepose.downscale import resolve_downscale, scene_source
from drivepose.errors import DriveposeError, OptimizerDivergedError
from drivepose.geometry import se3
from drivepose.model import PoseSet, Subsequence
from drivepose.nerf.checkpoint import Checkpointer, checkpoint_filename, run_key
from drivepose.nerf.data import SubsequenceData
from drivepose.nerf.device import resolve_device
from drivepose.nerf.losses import photometric_loss
from drivepose.nerf.proposal import distortion_loss
from drivepose.nerf.run_state import cpu_state
from drivepose.nerf.session import peak_memory_mb, run_session, whole_scene_subsequence
from drivepose.nerf.train import iteration_seed
from drivepose.plugin_api import OptimizerResult

from .camera_opt import ImagePoseCorrection, apply_in_world
from .model import CameraOnlyModel, ProposalSettings, camera_box
from .output import build_pose_set

METHOD = "nerfacto"


def pose_lr(c, iteration: int) -> float:
    """nerfstudio's ExponentialDecayScheduler (no warm-up ramp): log-linear from pose.lr to pose.lr_final over
    pose.lr_decay_steps, counted from the end of `pose.warmup`; 0 during the warm-up."""
    p = c.pose
    start = int(round(p.warmup * c.iterations))
    if iteration < start or p.lr == 0:
        return 0.0
    q = min((iteration - start) / p.lr_decay_steps, 1.0)
    return math.exp(math.log(p.lr) * (1.0 - q) + math.log(p.lr_final) * q)


@dataclasses.dataclass
class _Fit:
    """One subsequence's fit in progress: its data, base poses, field box, model, corrections and optimizers."""

    name: str
    data: SubsequenceData
    base: torch.Tensor  # (images, 4, 4) local-frame camera poses of the init
    box: tuple[np.ndarray, np.ndarray]
    model: CameraOnlyModel
    correction: ImagePoseCorrection
    field_opt: torch.optim.Optimizer
    pose_opt: torch.optim.Optimizer
    state: dict[str, Any]  # iteration, best_loss, ema_loss, log, elapsed_s: what a checkpoint resumes

    def checkpoint_state(self) -> dict[str, Any]:
        return {**self.state, "model": cpu_state(self.model), "correction": cpu_state(self.correction),
                "field_opt": self.field_opt.state_dict(), "pose_opt": self.pose_opt.state_dict()}


class _Run:
    def __init__(self, config, scene, init: PoseSet, subsequences: list[Subsequence], workdir, progress):
        self.cfg, self.scene, self.init, self.progress = config, scene, init, progress
        self.device = resolve_device(config.device)
        self.subsequences = subsequences or [whole_scene_subsequence(init)]
        self.cameras = [s for s in scene.cameras() if s in init.extrinsics]
        if not self.cameras:
            raise DriveposeError("nerfacto needs at least one camera", f"scene {scene.name}",
                                 "use a scene with camera images")
        lidars = [s for s in scene.lidars() if s in init.extrinsics]
        # Only the frame definition needs a LiDAR (SubsequenceData's local frame); its points are never used.
        self.lidars = [init.reference_sensor] if init.reference_sensor in lidars else lidars[:1]
        if not self.lidars:
            raise DriveposeError("nerfacto needs the scene's reference LiDAR to define its working frame",
                                 f"scene {scene.name}", "use a scene with a LiDAR sensor")
        self.config_dict = dataclasses.asdict(config)
        # the paper's MOISST factors: nerfacto is scored against MOISST at the same image size
        self.downscale = resolve_downscale(config.images.downscale, scene_source(scene), "moisst")
        self.checkpointer = Checkpointer(workdir, run_key(config, init, self.subsequences, scene.name,
                                                          self.downscale.factor), checkpoint_filename(METHOD))
        self.completed: dict[str, dict[str, Any]] = {}  # subsequence id -> its corrected images
        self.records: dict[str, Any] = {}
        self.current: dict[str, Any] | None = None

    # --- checkpoints ---------------------------------------------------------------------------------------
    def save(self, current: dict[str, Any] | None = None) -> None:
        self.checkpointer.save({"completed": self.completed, "records": self.records, "current": current})

    def restore(self) -> None:
        state = self.checkpointer.load()
        if state is None:
            return
        self.completed, self.records, self.current = state["completed"], state["records"], state["current"]
        self.progress.log(f"nerfacto: resuming from {self.checkpointer.path} "
                          f"(done: {sorted(self.completed) or 'nothing'})")

    # --- one subsequence -----------------------------------------------------------------------------------
    def fit(self, index: int, sub: Subsequence) -> None:
        """Fit one subsequence's field and per-image corrections (resumed from the checkpoint) and keep them."""
        if sub.id in self.completed:
            return
        data = SubsequenceData(self.scene, self.init, sub, self.cameras, self.lidars, self.device,
                               seed=self.cfg.seed + index, downscale=self.downscale.factor)
        if data.n_images == 0:
            self.completed[sub.id] = {"images": []}
            self.records[sub.id] = {"images": 0, "skipped": "no camera image inside the subsequence"}
            self.save()
            return
        fit = self._setup(index, sub, data)
        self._resume(fit, sub)
        self._train(fit, sub)
        self._store(fit, sub)

    def _setup(self, index: int, sub: Subsequence, data: SubsequenceData) -> _Fit:
        """The model in a box around the init's camera poses, fresh corrections and the optimizers."""
        c = self.cfg
        # Base poses from the init's own camera poses (honours per-frame overrides of a per-image init).
        T_world_from_cam0 = self._init_camera_poses(data)
        base = torch.as_tensor(data.T_local_from_world @ T_world_from_cam0, dtype=torch.float32,
                               device=self.device)
        b, f, s = c.box, c.field, c.sampling
        lo, hi = camera_box(base[:, :3, 3].cpu().numpy(), b.along_m, b.lateral_m, b.below_m, b.above_m)
        seed = c.seed * 1000 + index
        torch.manual_seed(seed)  # MLP initialisations
        model = CameraOnlyModel(data, lo, hi, f.cell_sizes_m, f.plane_channels, f.max_plane_resolution, f.hidden,
                                f.geo_features, f.appearance_dim, f.plane_combine, f.density_bias,
                                ProposalSettings(tuple(s.proposal_samples), s.camera_samples, s.linear_until_m,
                                                 s.uniform_mix, s.near_m, s.far_m), seed=seed).to(self.device)
        correction = ImagePoseCorrection(data.n_images).to(self.device)
        grid = model.field.grid_parameters()
        mlp = model.field.mlp_parameters() + list(model.sky.parameters())
        field_opt = torch.optim.Adam([{"params": grid, "lr": f.grid_lr}, {"params": mlp, "lr": f.mlp_lr}],
                                     betas=(0.9, 0.99), eps=1e-15, fused=True)  # fused: ~2x faster on CPU
        pose_opt = torch.optim.Adam([correction.params], lr=c.pose.lr, eps=1e-15)  # nerfstudio's camera_opt
        state = {"iteration": 0, "best_loss": math.inf, "ema_loss": None, "log": [], "elapsed_s": 0.0}
        return _Fit(f"nerfacto:{sub.id}", data, base, (lo, hi), model, correction, field_opt, pose_opt, state)

    def _resume(self, fit: _Fit, sub: Subsequence) -> None:
        """Continue from the checkpoint's interrupted fit of this subsequence, if it holds one."""
        cur, self.current = self.current, None
        if cur is None or cur.get("subsequence") != sub.id:
            return
        fit.model.load_state_dict(cur["model"])
        fit.correction.load_state_dict(cur["correction"])
        fit.field_opt.load_state_dict(cur["field_opt"])
        fit.pose_opt.load_state_dict(cur["pose_opt"])
        fit.state = {k: cur[k] for k in fit.state}

    def _train(self, fit: _Fit, sub: Subsequence) -> None:
        """The iterations left, with progress, log entries and checkpoints."""
        c, state = self.cfg, fit.state
        gen = torch.Generator(device=self.device)
        log_every, every = c.execution.log_every, c.execution.checkpoint_every
        with self.progress.task(fit.name, total=c.iterations) as task:
            if state["iteration"]:
                task.advance(state["iteration"])
            t_start = time.perf_counter() - state["elapsed_s"]
            acc: dict[str, float] = {}
            while state["iteration"] < c.iterations:
                lr_pose, losses = self._iteration(fit, state["iteration"], gen)
                for k, v in losses.items():
                    acc[k] = acc.get(k, 0.0) + v
                state["iteration"] += 1
                if state["iteration"] % log_every == 0 or state["iteration"] == c.iterations:
                    n = (state["iteration"] - 1) % log_every + 1
                    entry = self._log_entry(state, {k: v / n for k, v in acc.items()}, fit.correction, lr_pose,
                                            time.perf_counter() - t_start, fit.name)
                    acc = {}
                    task.advance(n, loss=entry["loss"], psnr=entry["psnr"], rot_deg=entry["max_rot_deg"],
                                 trans_cm=entry["max_trans_cm"])
                if every and state["iteration"] % every == 0 and state["iteration"] < c.iterations:
                    state["elapsed_s"] = time.perf_counter() - t_start
                    self.save({"subsequence": sub.id, **fit.checkpoint_state()})
            state["elapsed_s"] = time.perf_counter() - t_start
        params = [*fit.model.field.grid_parameters(), *fit.model.field.mlp_parameters(), *fit.model.sky.parameters()]
        if not all(bool(torch.isfinite(q).all()) for q in params):
            raise OptimizerDivergedError(f"the scene field became non-finite in {fit.name}", METHOD,
                                         "lower field.grid_lr / field.mlp_lr")

    def _iteration(self, fit: _Fit, it: int, gen: torch.Generator) -> tuple[float, dict[str, float]]:
        """One step of the field and the corrections; returns the pose learning rate and the losses."""
        c = self.cfg
        f = c.field.lr_final_ratio ** (it / c.iterations)
        fit.field_opt.param_groups[0]["lr"] = c.field.grid_lr * f
        fit.field_opt.param_groups[1]["lr"] = c.field.mlp_lr * f
        lr_pose = pose_lr(c, it)
        fit.pose_opt.param_groups[0]["lr"] = lr_pose
        gen.manual_seed(iteration_seed(c.seed, fit.name, it))
        batch = fit.data.sample_pixels(c.camera_rays, gen)
        base = fit.base[batch["image"]]
        T = fit.correction.apply(base, batch["image"]) if lr_pose > 0 else base  # warm-up: no pose graph at all
        dirs = (T[:, :3, :3] @ batch["dirs"][:, :, None])[:, :, 0]
        out = fit.model.render(T[:, :3, 3], dirs, batch["sensor"], gen)
        l_rgb = photometric_loss(out["rgb"], batch["rgb"])
        l_dist = distortion_loss(out["weights"], out["spacing"]) if out["weights"] is not None \
            else torch.zeros((), device=self.device)
        reg = fit.correction.regulariser(c.pose.trans_l2_penalty, c.pose.rot_l2_penalty)
        loss = c.losses.rgb_weight * l_rgb + c.losses.distortion_weight * l_dist + reg
        self._guard(loss, it, fit.name, fit.state,
                    {"rgb_mse": float(l_rgb.detach()), "distortion": float(l_dist.detach())})
        fit.field_opt.zero_grad(set_to_none=True)
        fit.pose_opt.zero_grad(set_to_none=True)
        loss.backward()
        fit.field_opt.step()
        if lr_pose > 0:
            fit.pose_opt.step()
        if not bool(torch.isfinite(fit.correction.params).all()):
            raise OptimizerDivergedError(f"a per-image pose correction became non-finite at iteration {it} "
                                         f"of {fit.name}", METHOD, "lower pose.lr, or check the inputs")
        return lr_pose, {"loss": float(loss.detach()), "rgb_mse": float(l_rgb.detach()),
                         "distortion": float(l_dist.detach())}

    def _store(self, fit: _Fit, sub: Subsequence) -> None:
        """Keep the fitted corrections of the subsequence's images and its record; checkpoint."""
        data, state = fit.data, fit.state
        lo, hi = fit.box
        self.completed[sub.id] = {
            "twists": fit.correction.params.detach().cpu().double().numpy(),
            "frame_index": data.image_frame_index.copy(),
            "sensor": [data.cameras[int(i)] for i in data.image_sensor.cpu().numpy()],
            "timestamps_ns": data.image_timestamps_ns.copy(),
            "T_world_from_local": data.T_world_from_local.copy(),
        }
        rot, trans = fit.correction.magnitudes()
        self.records[sub.id] = {"iterations": self.cfg.iterations, "wall_s": round(state["elapsed_s"], 2),
                                "images": int(data.n_images), "box_min": [float(x) for x in lo],
                                "box_max": [float(x) for x in hi],
                                "final_psnr": state["log"][-1]["psnr"] if state["log"] else None,
                                "correction_rot_deg": {"mean": float(rot.mean()), "max": float(rot.max())},
                                "correction_trans_cm": {"mean": float(trans.mean()), "max": float(trans.max())},
                                "log": state["log"]}
        self.save()

    def _init_camera_poses(self, data: SubsequenceData) -> np.ndarray:
        T = np.zeros((data.n_images, 4, 4))
        sensors = data.image_sensor.cpu().numpy()
        for ci, cam in enumerate(data.cameras):
            m = sensors == ci
            if m.any():
                T[m] = self.init.T_world_from_sensor(cam, data.image_timestamps_ns[m], outside="clamp")
        return T

    def _guard(self, loss: torch.Tensor, it: int, name: str, state: dict, parts: dict[str, float]) -> None:
        value = float(loss.detach())
        if not math.isfinite(value):
            raise OptimizerDivergedError(f"the loss became {value} at iteration {it} of {name}", METHOD,
                                         "lower the learning rates (field.grid_lr, field.mlp_lr, pose.lr)")
        state["ema_loss"] = value if state["ema_loss"] is None else 0.9 * state["ema_loss"] + 0.1 * value
        if it >= max(20, int(0.05 * self.cfg.iterations)):
            if value > self.cfg.safety.divergence_factor * state["best_loss"]:
                detail = ", ".join(f"{k} {v:.4g}" for k, v in parts.items())
                raise OptimizerDivergedError(
                    f"the loss blew up at iteration {it} of {name}: {value:.4g} vs a best running average of "
                    f"{state['best_loss']:.4g} ({detail})", METHOD,
                    "lower the learning rates or raise safety.divergence_factor")
            state["best_loss"] = min(state["best_loss"], state["ema_loss"])

    def _log_entry(self, state: dict, avg: dict[str, float], correction: ImagePoseCorrection, lr_pose: float,
                   elapsed: float, name: str) -> dict[str, Any]:
        rot, trans = correction.magnitudes()
        c = self.cfg
        if rot.max() > c.safety.max_correction_deg or trans.max() > 100.0 * c.safety.max_correction_m:
            k = int(np.argmax(rot / c.safety.max_correction_deg + trans / (100.0 * c.safety.max_correction_m)))
            raise OptimizerDivergedError(
                f"the pose correction of image {k} reached {rot[k]:.2f} deg / {trans[k]:.1f} cm in {name}", METHOD,
                "lower pose.lr, or raise safety.max_correction_deg / _m if the initial poses are really that far off")
        entry = {"iteration": state["iteration"], "time_s": round(elapsed, 3),
                 **{k: float(v) for k, v in avg.items()},
                 "psnr": float(-10.0 * math.log10(max(avg.get("rgb_mse", 1.0), 1e-10))), "pose_lr": lr_pose,
                 "mean_rot_deg": float(rot.mean()), "max_rot_deg": float(rot.max()),
                 "mean_trans_cm": float(trans.mean()), "max_trans_cm": float(trans.max())}
        state["log"].append(entry)
        return entry

    # --- result --------------------------------------------------------------------------------------------
    def result(self, wall_s: float) -> OptimizerResult:
        init = self.init
        candidates: dict[str, dict[int, tuple[float, np.ndarray]]] = {cam: {} for cam in self.cameras}
        by_id = {s.id: s for s in self.subsequences}
        for sub_id, done in self.completed.items():
            if not len(done.get("sensor", [])):
                continue
            sub = by_id[sub_id]
            ts = np.asarray(done["timestamps_ns"], np.int64)
            sensors = np.asarray(done["sensor"])
            T0 = np.zeros((len(ts), 4, 4))
            for cam in set(done["sensor"]):
                m = sensors == cam
                T0[m] = init.T_world_from_sensor(cam, ts[m], outside="clamp")
            T_new = apply_in_world(T0, done["twists"], done["T_world_from_local"])
            score = np.minimum(ts - sub.start_ns, sub.end_ns - ts).astype(np.float64)
            for k in range(len(ts)):
                cam, frame = str(sensors[k]), int(done["frame_index"][k])
                if frame not in candidates[cam] or score[k] > candidates[cam][frame][0]:
                    candidates[cam][frame] = (float(score[k]), T_new[k])
        camera_frames = {cam: self.scene.frames(cam).timestamps_ns for cam in self.cameras}
        metadata = {"method": METHOD, "init": init.name, "seed": self.cfg.seed, "device": str(self.device)}
        pose_set, spread = build_pose_set(init, METHOD, camera_frames, candidates, metadata)
        derived = {}
        for cam in self.cameras:
            r, t = se3.relative_error(pose_set.extrinsics[cam], init.extrinsics[cam])
            derived[cam] = {"rot_deg": float(r), "trans_cm": float(100 * t)}
        record = {
            "method": METHOD, "config": self.config_dict, "device": str(self.device), "torch": torch.__version__,
            "wall_time_s": round(wall_s, 2), "peak_memory_mb": round(peak_memory_mb(self.device), 1),
            "images": self.downscale.record(), "subsequences": self.records,
            "corrected_frames": {cam: len(candidates[cam]) for cam in self.cameras},
            "rig_spread": spread,
            "derived_extrinsic_change": derived,
            "note": "per-image poses in sensor_trajectories; the extrinsic is their mean, rig_spread its spread",
        }
        return OptimizerResult(pose_set, record)


def run_nerfacto(config, scene, init: PoseSet, subsequences: list[Subsequence], workdir: Path | None,
                 progress) -> OptimizerResult:
    start = time.perf_counter()
    run = _Run(config, scene, init, subsequences, workdir, progress)
    progress.log(f"{METHOD}: {run.downscale.describe()}")
    with run_session(run, config):
        for index, sub in enumerate(run.subsequences):
            run.fit(index, sub)
        return run.result(time.perf_counter() - start)
