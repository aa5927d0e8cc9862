"""Triangulation metrics (Herau et al., "Triangulation metrics"): COLMAP triangulates SIFT matches with the
evaluated poses held fixed; better poses give a lower mean reprojection error and longer tracks.

`reprojection` and `track-length` share one computation: features and matches are cached per scene, the
triangulation per (pose set content, subsequence), so the second metric on a pose set costs nothing and a second
pose set costs only its triangulation. Protocol and caveats: docs/metrics.md.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

from drivepose.plugin_api import MetricValue

from .._config import ReprojectionConfig, TrackLengthConfig


def _triangulation(metric: Any, scene: Any, poses: Any, subsequence: Any, workdir: Path, progress: Any):
    from .._cache import cache_root
    from .triangulation import require_points, triangulate

    tri = triangulate(scene, poses, subsequence, metric.config, cache_root(workdir), progress)
    where = f"{scene.name}, subsequence {subsequence.id if subsequence is not None else 'all'}, poses {poses.name}"
    require_points(tri, metric.config, where)
    return tri


def _details(metric: Any, scene: Any, tri: Any) -> dict[str, Any]:
    """The triangulation's details, with the cameras COLMAP cannot model and why (`mei` fisheyes)."""
    from .features import cameras_left_out

    d = tri.details()
    left_out = cameras_left_out(scene, metric.config)
    if left_out:
        d["cameras_left_out"] = left_out
    return d


class ReprojectionError:
    """Mean reprojection error (px) of the points COLMAP triangulates from SIFT matches with the poses held fixed
    (point-only bundle adjustment, COLMAP's 4 px / 1.5 deg filters). Lower is better."""

    name: ClassVar[str] = "reprojection"
    unit: ClassVar[str] = "px"
    higher_is_better: ClassVar[bool] = False
    needs: ClassVar[tuple[str, ...]] = ("camera",)
    requires: ClassVar[dict[str, str]] = {"pycolmap": "colmap"}
    Config: ClassVar[type] = ReprojectionConfig

    def __init__(self, config: ReprojectionConfig | None = None):
        self.config = config if config is not None else ReprojectionConfig()

    def evaluate(self, scene: Any, poses: Any, subsequence: Any, workdir: Path, progress: Any) -> MetricValue:
        tri = _triangulation(self, scene, poses, subsequence, workdir, progress)
        return MetricValue(tri.summary["mean_reprojection_error_px"], self.unit, _details(self, scene, tri))


class TrackLength:
    """Mean track length (images observing each point) of the points COLMAP triangulates with the poses held
    fixed. Higher is better: consistent poses let matches chain into long tracks."""

    name: ClassVar[str] = "track-length"
    unit: ClassVar[str] = "obs"
    higher_is_better: ClassVar[bool] = True
    needs: ClassVar[tuple[str, ...]] = ("camera",)
    requires: ClassVar[dict[str, str]] = {"pycolmap": "colmap"}
    Config: ClassVar[type] = TrackLengthConfig

    def __init__(self, config: TrackLengthConfig | None = None):
        self.config = config if config is not None else TrackLengthConfig()

    def evaluate(self, scene: Any, poses: Any, subsequence: Any, workdir: Path, progress: Any) -> MetricValue:
        tri = _triangulation(self, scene, poses, subsequence, workdir, progress)
        return MetricValue(tri.summary["mean_track_length"], self.unit, _details(self, scene, tri))


__all__ = ["ReprojectionError", "TrackLength"]
