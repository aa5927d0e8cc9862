"""The one computation `psnr`, `ssim` and `lpips` share: fit the field with the evaluated poses frozen on the
training frames, render the held-out frames completely, and cache the renders.

Cache: `STORE/cache/metrics/_nvs/renders-<key>.npz` + `.json` when the metric's `workdir` is the evaluation
runner's `STORE/cache/metrics/<metric>/` (STORE: the scene folder, or its folder in `--cache-dir`; see
`drivepose_metrics._cache`), else `<workdir>/_nvs/`. The key hashes the scene, the pose set's
content, the subsequence's bounds, the fit fields of the config (`images.downscale` as the factor it resolves to)
and the image files' sizes and times; the `.json` is written last, so an interrupted fit leaves no entry and a
rerun fits again. The renders are stored as uint8 (like the images they are compared with) with the real images
and the static-pixel masks, so the three metrics only score them.

The images are loaded, fitted, rendered and scored at 1/`images.downscale` (null: the paper's MOISST factor of
the scene's dataset, `drivepose.downscale`); the real images compared with the renders are the same downscaled
ones the field was fitted on.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._cache import cache_root as _shared_cache_root
from .config import NvsConfig, fit_settings, frozen_poses

SHARED_DIR = "_nvs"
CACHE_VERSION = 1


@dataclass
class Renders:
    """Held-out images of one (scene, subsequence, pose set): rendered, real, static masks (padded to H x W)."""

    rendered: np.ndarray  # (n, H, W, 3) uint8
    real: np.ndarray  # (n, H, W, 3) uint8
    static: np.ndarray  # (n, H, W) bool, True = scored pixel
    sizes: np.ndarray  # (n, 2) int: (h, w) of each image
    names: list[str]  # "<camera>/<frame index>"
    info: dict[str, Any]  # split, timings, training PSNR, cache flags

    def __len__(self) -> int:
        return len(self.names)

    def image(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rendered, real, static) of held-out image i at its own size."""
        h, w = (int(x) for x in self.sizes[i])
        return self.rendered[i, :h, :w], self.real[i, :h, :w], self.static[i, :h, :w]

    def camera(self, i: int) -> str:
        return self.names[i].rsplit("/", 1)[0]


def cache_root(workdir: Path) -> Path:
    """`STORE/cache/metrics/_nvs` beside the runner's per-metric workdirs, else `<workdir>/_nvs`."""
    return _shared_cache_root(workdir, SHARED_DIR)


def where(scene: Any, poses: Any, subsequence: Any) -> str:
    return f"{scene.name}, subsequence {subsequence.id if subsequence is not None else 'all'}, poses {poses.name}"


def _unit(poses: Any, subsequence: Any):
    """The subsequence, or the pose set's whole time span when None (as the optimizers do)."""
    if subsequence is not None:
        return subsequence
    from drivepose.model import Subsequence

    t = poses.trajectory
    return Subsequence("all", t.start_ns, t.end_ns, float(t.travelled_distance()[-1]), 0, len(t) - 1)


def _sensors(scene: Any, poses: Any, cfg: NvsConfig, place: str) -> tuple[list[str], list[str]]:
    from drivepose.errors import MetricUnavailableError

    cameras = [c for c in scene.cameras() if c in poses.extrinsics]
    if cfg.cameras:
        unknown = [c for c in cfg.cameras if c not in cameras]
        if unknown:
            raise MetricUnavailableError(f"camera {unknown[0]!r} is not in the pose set", place,
                                         f"set cameras to some of {cameras} (or empty for all)")
        cameras = [c for c in cameras if c in cfg.cameras]
    lidars = [s for s in scene.lidars() if s in poses.extrinsics]
    if not cameras:
        raise MetricUnavailableError("no camera to render", place, "use a scene and pose set with cameras")
    if not lidars:
        raise MetricUnavailableError("no LiDAR: the NVS field is LiDAR-supervised", place,
                                     "use a scene with a LiDAR sensor")
    return cameras, lidars


def _image_files_key(scene: Any, cameras: list[str]) -> list:
    """Sizes and modification times of the first and last image of each camera: a re-converted scene refits."""
    out = []
    for cam in cameras:
        frames = scene.frames(cam)
        if len(frames) == 0:
            continue
        first, last = frames[0].path, frames[len(frames) - 1].path
        out.append([cam, len(frames), os.stat(first).st_mtime_ns, os.stat(last).st_mtime_ns])
    return out


def image_downscale(scene: Any, cfg: NvsConfig):
    """The `drivepose.downscale.Downscale` the fit loads its images at: `images.downscale`, else the paper's
    MOISST factor of the scene's dataset (the optimizers' field and this one see images of the same size)."""
    from drivepose.downscale import resolve_downscale, scene_source

    return resolve_downscale(cfg.images.downscale, scene_source(scene), "moisst")


def fit_key(scene: Any, poses: Any, subsequence: Any, cfg: NvsConfig) -> str:
    from drivepose.downscale import with_downscale
    from drivepose.evaluation.runner import pose_set_hash

    from .._cache import digest

    unit = _unit(poses, subsequence)
    cameras, _ = _sensors(scene, poses, cfg, where(scene, poses, subsequence))
    settings = with_downscale(fit_settings(cfg), image_downscale(scene, cfg).factor)  # the factor used, not null
    return digest(CACHE_VERSION, scene.name, pose_set_hash(poses), [unit.id, int(unit.start_ns), int(unit.end_ns)],
                  settings, _image_files_key(scene, cameras))


def load_or_fit(scene: Any, poses: Any, subsequence: Any, cfg: NvsConfig, workdir: Path, progress: Any) -> Renders:
    """The held-out renders of (scene, subsequence, pose set) from the cache, or fit + render + store them."""
    from drivepose.atomic import write_json, write_npz

    from .._cache import STATS

    key = fit_key(scene, poses, subsequence, cfg)
    root = cache_root(workdir)
    npz, meta = root / f"renders-{key}.npz", root / f"renders-{key}.json"
    if npz.is_file() and meta.is_file():
        try:
            info = json.loads(meta.read_text())
            with np.load(npz) as z:
                renders = Renders(z["rendered"], z["real"], z["static"], z["sizes"], list(info["names"]),
                                  {**info["info"], "fit_cached": True})
            STATS["nvs_fit.reused"] += 1
            return renders
        except (OSError, ValueError, KeyError):  # a damaged entry is recomputed
            pass
    STATS["nvs_fit.computed"] += 1
    renders = fit_and_render(scene, poses, subsequence, cfg, progress)
    write_npz(npz, rendered=renders.rendered, real=renders.real, static=renders.static, sizes=renders.sizes)
    write_json(meta, {"key": key, "names": renders.names, "info": renders.info})
    return renders


def fit_and_render(scene: Any, poses: Any, subsequence: Any, cfg: NvsConfig, progress: Any) -> Renders:
    """Fit the field on the training frames with `poses` frozen, render every held-out frame."""
    import torch

    from drivepose.errors import DriveposeError, MetricUnavailableError, OptimizerDivergedError
    from drivepose.nerf.config import validate_field_fit
    from drivepose.nerf.data import LidarFilter, SubsequenceData
    from drivepose.nerf.device import deterministic, resolve_device
    from drivepose.nerf.holdout import HeldOutImages, render_image
    from drivepose.nerf.model import SubsequenceModel
    from drivepose.nerf.pose import ExtrinsicCorrection
    from drivepose.nerf.train import StageRunner, StageSpec

    place = where(scene, poses, subsequence)
    cfg = validate_field_fit(frozen_poses(cfg))
    device = resolve_device(cfg.device)
    unit = _unit(poses, subsequence)
    cameras, lidars = _sensors(scene, poses, cfg, place)
    downscale = image_downscale(scene, cfg)
    progress.log(f"NVS field ({poses.name}, {unit.id}): {downscale.describe()}")
    t0 = time.perf_counter()
    try:
        data = SubsequenceData(scene, poses, unit, cameras, lidars, device,
                               LidarFilter(dynamic_margin_m=cfg.sampling.dynamic_margin_m,
                                           max_points_per_scan=cfg.sampling.lidar_max_points_per_scan or None),
                               seed=cfg.seed, downscale=downscale.factor)
    except MetricUnavailableError:
        raise
    except DriveposeError as e:  # e.g. no LiDAR scan inside the subsequence
        raise MetricUnavailableError(e.what, place, e.fix) from None
    try:
        held = HeldOutImages(data, cfg.holdout_every, cfg.holdout_offset)
    except ValueError as e:
        raise MetricUnavailableError(str(e), place, "set holdout_every >= 2 and 0 <= holdout_offset < every") from None
    if len(held.held_out) < max(cfg.min_held_out_images, 1) or len(held.train) == 0:
        raise MetricUnavailableError(
            f"too few images to hold out: {data.n_images} image(s) of {len(cameras)} camera(s) give "
            f"{len(held.train)} training and {len(held.held_out)} held-out image(s) (need at least "
            f"{max(cfg.min_held_out_images, 1)} held out and one to train on)", place,
            "evaluate a longer subsequence or lower min_held_out_images")
    if len(data.valid_pixels) == 0:
        raise MetricUnavailableError("every training pixel is masked as dynamic", place)
    load_s = time.perf_counter() - t0

    with deterministic(cfg.deterministic, device), torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        model = SubsequenceModel(data, cfg, seed=cfg.seed).to(device)
        no_corrections = ExtrinsicCorrection([], 1, cfg.pose.translation_unit_m, cfg.pose.rotation_unit_rad).to(device)
        spec = StageSpec(f"NVS field ({poses.name}, {unit.id})", [model], [0], cfg.iterations, calibrate=False,
                         seed=cfg.seed, pose_warmup=1.0, trajectory_start=1.0,
                         coarse_to_fine=(cfg.schedule.coarse_to_fine_start, cfg.schedule.coarse_to_fine_end),
                         frequencies=(0.0, 0.0), trajectory_from_cameras=False, camera_rays=cfg.camera_rays,
                         lidar_rays=cfg.lidar_rays, geometry_warmup=cfg.schedule.geometry_warmup, method="nvs")
        runner = StageRunner(spec, no_corrections, cfg, device)
        t1 = time.perf_counter()
        try:
            runner.run(progress)
        except OptimizerDivergedError as e:  # this pose set cannot be scored with these options; others may
            raise MetricUnavailableError(f"the NVS field diverged: {e.what}", place, e.fix) from None
        fit_s = time.perf_counter() - t1
        with torch.no_grad():
            drift = float(model.trajectory.twists(model.trajectory.knots).abs().max()) \
                if len(model.trajectory.knots) else 0.0
        if drift > 1e-9:  # the protocol's premise: the evaluated poses are not refined
            raise DriveposeError(f"the evaluated poses moved during the NVS fit (T_cor {drift:.3g})", place,
                                 "report this bug: the NVS fit must keep every pose learning rate at 0")
        t2 = time.perf_counter()
        with torch.no_grad():
            T_local_from_camera = model.camera_poses(no_corrections, 0, False)
        n = len(held.held_out)
        rendered = np.zeros((n, data.H, data.W, 3), np.uint8)
        real = np.zeros_like(rendered)
        static = np.zeros((n, data.H, data.W), bool)
        sizes = np.zeros((n, 2), np.int64)
        names = []
        gen = torch.Generator(device=device)
        with progress.task(f"NVS render ({poses.name}, {unit.id})", total=n) as task:
            for i, k in enumerate(held.held_out):
                gen.manual_seed(cfg.seed * 1_000_003 + int(k))  # the sample jitter of each image is fixed
                rgb = render_image(model, T_local_from_camera, int(k), cfg.render_chunk, gen)
                if not np.isfinite(rgb).all():
                    raise MetricUnavailableError(f"the field rendered non-finite colours for image {int(k)}", place,
                                                 "lower field.grid_lr / field.mlp_lr")
                h, w = held.size(int(k))
                rendered[i, :h, :w] = np.round(rgb * 255.0).astype(np.uint8)
                real[i, :h, :w] = held.real(int(k))
                static[i, :h, :w] = held.static_mask(int(k))
                sizes[i] = (h, w)
                names.append(f"{held.camera(int(k))}/{int(data.image_frame_index[k])}")
                task.advance(1)
        render_s = time.perf_counter() - t2
    last = spec.log[-1] if spec.log else {}
    info = {"images": int(data.n_images), "images_train": int(len(held.train)),
            "images_held_out": int(n), "held_out_per_camera": held.per_camera(held.held_out),
            "train_per_camera": held.per_camera(held.train), "holdout_every": cfg.holdout_every,
            "holdout_offset": cfg.holdout_offset, "iterations": cfg.iterations,
            "image_downscale": downscale.factor, "image_downscale_reason": downscale.reason,
            "train_psnr_db": _finite(last.get("psnr")),
            "load_s": round(load_s, 3), "fit_s": round(fit_s, 3), "render_s": round(render_s, 3),
            "device": str(device), "fit_cached": False}
    return Renders(rendered, real, static, sizes, names, info)


def _finite(x: Any) -> float | None:
    """A JSON-safe number: None for a missing or non-finite value."""
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return round(x, 3) if np.isfinite(x) else None


__all__ = ["Renders", "load_or_fit", "fit_and_render", "fit_key", "cache_root"]
