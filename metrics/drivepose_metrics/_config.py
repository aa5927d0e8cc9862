"""Configuration dataclasses of the triangulation and mesh metrics (imports nothing heavy).

No `from __future__ import annotations` here: the CLI's `--set key=value` coercion reads the real field types.
The four metrics `reprojection`, `track-length`, `p2m` and `prec` share one computation per (scene, pose set,
subsequence): with the same feature/triangulation fields they share the cached features, matches and
triangulation, and `p2m`/`prec` with the same mesh fields share the mesh.
"""
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, Literal


def _f(default: Any, help: str) -> Any:
    """A field with its help text (shown by `drivepose plugins show`; kept through Config inheritance)."""
    return field(default=default, metadata={"help": help})


@dataclass
class TriangulationConfig:
    """SIFT features + matching (pose-independent, cached per scene) and COLMAP triangulation with fixed poses."""

    max_features: int = _f(8192, "SIFT features per image (COLMAP's default)")
    pairing: Literal["rig", "exhaustive"] = _f("rig", "rig: sequential within each camera + cross-camera by time")
    match_window: int = _f(10, "rig pairing: frames ahead matched within one camera")
    cross_camera_window: int = _f(3, "rig pairing: other cameras' frames within this many frame periods")
    max_ratio: float = _f(0.8, "SIFT ratio test")
    min_num_inliers: int = _f(15, "geometric verification: inlier matches for a pair to count")
    ransac_max_error_px: float = _f(4.0, "geometric verification RANSAC threshold")
    use_masks: bool = _f(True, "no features in dynamic-mask pixels")
    cameras: tuple[str, ...] = _f((), "cameras to use; empty = every camera of the scene")
    filter_max_reproj_error_px: float = _f(4.0, "COLMAP point filter after the point-only bundle adjustment")
    filter_min_tri_angle_deg: float = _f(1.5, "COLMAP point filter: minimum triangulation angle")
    min_images: int = _f(3, "fewer images in the subsequence: the metric is unavailable")
    min_points: int = _f(10, "fewer triangulated points: the metric is unavailable")
    num_threads: int = _f(1, "COLMAP matching and triangulation threads (-1: all cores): more are faster but make "
                             "the values depend on thread timing (docs/metrics.md, Reproducibility); SIFT "
                             "extraction always uses one; not part of the results' cache key")

    # how the result is computed, not what it is: left out of the cache keys (drivepose.config.execution_fields)
    EXECUTION_FIELDS: ClassVar[tuple[str, ...]] = ("num_threads",)


@dataclass
class ReprojectionConfig(TriangulationConfig):
    """Mean reprojection error (px) of the points COLMAP triangulates with the poses held fixed."""


@dataclass
class TrackLengthConfig(TriangulationConfig):
    """Mean track length (observations per point) of the points COLMAP triangulates with the poses held fixed."""


@dataclass
class MeshConfig(TriangulationConfig):
    """Mesh from the triangulated points (Delaunay + visibility) compared with the accumulated LiDAR."""

    labelling: Literal["graphcut", "carving"] = _f("graphcut", "free/occupied labelling of the tetrahedra")
    min_support: int = _f(1, "carving: a tetrahedron is free when at least this many lines of sight cross it")
    quality_weight: float = _f(
        1.0, "graph cut: weight of the surface-quality term (Labatut's beta); 0 = visibility only")
    max_triangle_edge_m: float = _f(0.0, "drop mesh triangles with a longer edge (0 = keep all)")
    max_walk_steps: int = _f(4000, "ray walk: tetrahedra visited per line of sight at most")
    lidar_max_depth_m: float = _f(
        30.0, "LiDAR points count only up to this depth (camera z) in an image that sees them")
    lidar_min_views: int = _f(
        1, "LiDAR points count only inside the image of at least this many of the subsequence's images")
    lidar_max_points: int = _f(200_000, "random subset of the accumulated LiDAR points (fixed seed)")
    lidar_frame_stride: int = _f(1, "use every n-th LiDAR sweep")
    drop_dynamic_points: bool = _f(True, "also drop LiDAR points inside moving boxes (when the scene has boxes)")
    dynamic_margin_m: float = _f(0.5, "margin (m) around moving boxes")
    seed: int = _f(0, "seed of the LiDAR subset")


@dataclass
class P2MConfig(MeshConfig):
    """Mean distance (m) from the LiDAR points seen by the cameras to the image mesh."""


@dataclass
class PrecConfig(MeshConfig):
    """Fraction of the LiDAR points seen by the cameras within `threshold_m` of the image mesh."""

    threshold_m: float = _f(0.15, "a LiDAR point within this distance (m) of the mesh is precise")


TRIANGULATION_FIELDS = tuple(f.name for f in fields(TriangulationConfig)
                             if f.name not in TriangulationConfig.EXECUTION_FIELDS)
FEATURE_FIELDS = ("max_features", "pairing", "match_window", "cross_camera_window", "max_ratio", "min_num_inliers",
                  "ransac_max_error_px", "use_masks", "cameras")  # what the feature/match cache depends on
MESH_FIELDS = ("labelling", "min_support", "quality_weight", "max_triangle_edge_m", "max_walk_steps")
LIDAR_FIELDS = ("lidar_max_depth_m", "lidar_min_views", "lidar_max_points", "lidar_frame_stride",
                "drop_dynamic_points", "dynamic_margin_m", "seed")
