"""Novel-view-synthesis metrics (Herau et al., "Novel View Synthesis", the "NeRF-LiDAR" model):

- `psnr` (dB, higher is better), `ssim` (higher is better, scikit-image), `lpips` (lower is better, `lpips`).

Per (scene, subsequence, pose set) one neural field (`drivepose.nerf`: tri-planes, LiDAR-guided sampling, one
appearance embedding per camera) is trained with the evaluated poses frozen and LiDAR supervision on one camera
frame out of two (per camera, time order) and renders the other frames completely; each metric compares those
renders with the real images over their static pixels (dynamic-object masks excluded). The fit and the renders
are cached (`fit.py`), so the second and third metric cost only their scores. Protocol: docs/metrics.md.

Importing this package is cheap: torch, scikit-image and lpips are imported when a metric runs.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable, ClassVar

from drivepose.plugin_api import MetricValue

from .config import LpipsConfig, NvsConfig, PsnrConfig, SsimConfig


class _NvsMetric:
    needs: ClassVar[tuple[str, ...]] = ("camera", "lidar")
    requires: ClassVar[dict[str, str]] = {"torch": "nerf"}
    name: ClassVar[str]
    unit: ClassVar[str]
    higher_is_better: ClassVar[bool]

    family: ClassVar[str] = "nvs"  # the leaderboard's "Novel view synthesis" table
    # `drivepose demo`: fewer iterations than the optimizers (whose fields also have to move the poses), and on the
    # default scene one image in four held out instead of the protocol's one in two (rendering the held-out images
    # cost more than the fit)
    demo_overrides: ClassVar[dict[str, list[str]]] = {
        "full": ["iterations=120", "holdout_every=4"],
        "quick": ["iterations=30", "camera_rays=1024", "lidar_rays=512"],
        "test": ["iterations=8", "camera_rays=256", "lidar_rays=128", "sampling.camera_samples=8",
                 "field.cell_sizes_m=[1.6, 0.4]", "field.plane_channels=4", "field.hidden=16"],
    }

    def __init__(self, config: NvsConfig | None = None):
        from .config import validate

        self.config = validate(config if config is not None else self.Config())

    def scorer(self, place: str) -> Callable:
        """(rendered, real, static) -> per-image score; raises MetricUnavailableError when it cannot run."""
        raise NotImplementedError

    def evaluate(self, scene: Any, poses: Any, subsequence: Any, workdir: Path, progress: Any) -> MetricValue:
        import numpy as np

        from drivepose.errors import MetricUnavailableError

        from .fit import load_or_fit, where

        place = where(scene, poses, subsequence)
        try:
            score = self.scorer(place)  # before the fit: a metric that cannot run here costs nothing
            renders = load_or_fit(scene, poses, subsequence, self.config, workdir, progress)
        except MetricUnavailableError as e:  # the result says why (weights missing, too few images, no LiDAR)
            return MetricValue(None, self.unit, reason=e.one_line())
        t0 = time.perf_counter()
        per_image = [score(*renders.image(i)) for i in range(len(renders))]
        values = np.asarray(per_image, dtype=np.float64)
        finite = np.isfinite(values)
        details = {**renders.info, "score_s": round(time.perf_counter() - t0, 3),
                   "per_image": {n: (float(v) if np.isfinite(v) else None) for n, v in zip(renders.names, values)}}
        if not finite.any():
            return MetricValue(None, self.unit, details, reason=f"no held-out image has static pixels to score "
                                                              f"({place})")
        per_camera = {}
        for cam in dict.fromkeys(renders.camera(i) for i in range(len(renders))):
            v = [values[i] for i in range(len(renders)) if renders.camera(i) == cam and finite[i]]
            per_camera[cam] = float(np.mean(v)) if v else None
        details["per_camera"] = per_camera
        details["images_scored"] = int(finite.sum())
        return MetricValue(float(values[finite].mean()), self.unit, details)


class Psnr(_NvsMetric):
    """PSNR (dB) of the held-out camera frames rendered by a LiDAR-supervised field fitted with the evaluated
    poses frozen on the other frames; per image over its static pixels, then the mean. Higher is better."""

    name: ClassVar[str] = "psnr"
    unit: ClassVar[str] = "dB"
    higher_is_better: ClassVar[bool] = True
    Config: ClassVar[type] = PsnrConfig

    def scorer(self, place: str) -> Callable:
        from .scores import psnr

        return psnr


class Ssim(_NvsMetric):
    """SSIM of the held-out frames (same field as `psnr`; scikit-image, Gaussian window, static pixels only).
    Higher is better."""

    name: ClassVar[str] = "ssim"
    unit: ClassVar[str] = ""
    higher_is_better: ClassVar[bool] = True
    Config: ClassVar[type] = SsimConfig
    requires: ClassVar[dict[str, str]] = {"torch": "nerf", "skimage": "nerf"}

    def scorer(self, place: str) -> Callable:
        from .scores import ssim

        return ssim


class Lpips(_NvsMetric):
    """LPIPS of the held-out frames (same field as `psnr`; the `lpips` package, AlexNet backbone, spatial map
    averaged over the static pixels). Lower is better. Unavailable, with the file and folder to put the
    backbone weights in, when torchvision's ImageNet weights are not on disk (they are never downloaded)."""

    name: ClassVar[str] = "lpips"
    unit: ClassVar[str] = ""
    higher_is_better: ClassVar[bool] = False
    Config: ClassVar[type] = LpipsConfig

    def scorer(self, place: str) -> Callable:
        from drivepose.errors import MetricUnavailableError

        from ..lpips_backend import load_lpips
        from .scores import lpips_scorer

        c = self.config
        device = "cpu"
        if c.device != "cpu":
            from drivepose.nerf.device import resolve_device

            device = str(resolve_device(c.device))
        fn = load_lpips(c.backbone.net, device, pnet_rand=c.backbone.pnet_rand, spatial=True, seed=c.backbone.seed)
        if isinstance(fn, str):
            raise MetricUnavailableError(f"LPIPS cannot run here: {fn}", place,
                                         "provide what is missing (docs/metrics.md, LPIPS weights), or set "
                                         "lpips.backbone.pnet_rand=true to check the plumbing with a random backbone")
        return lpips_scorer(fn)

    def evaluate(self, scene: Any, poses: Any, subsequence: Any, workdir: Path, progress: Any) -> MetricValue:
        mv = super().evaluate(scene, poses, subsequence, workdir, progress)
        mv.details.update({"lpips_net": self.config.backbone.net, "lpips_pnet_rand": self.config.backbone.pnet_rand})
        return mv


__all__ = ["Psnr", "Ssim", "Lpips", "NvsConfig", "PsnrConfig", "SsimConfig", "LpipsConfig"]
