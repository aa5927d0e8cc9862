"""Which part of a subsequence each camera saw, and how much of another sensor's view falls inside it (SOAC's
spatio-temporal overlap, Herau et al., CVPR 2024).

A camera's *visibility grid* marks the voxels of the LiDAR occupancy grid (`occupancy.OccupancyGrid`, built from
the scans with the initial poses) that the camera saw at some time of the subsequence: a voxel is visible in an
image when its centre projects inside the image (the camera's own model, distortion included), lies between
`near_m` and `far_m`, and is not behind the surface that image saw at that pixel (a z-buffer from the occupancy
ray march at every `stride_px`-th pixel, with `tolerance_m` of slack for the dilated voxels). The union over the
camera's images of the subsequence is its visible part of the scene: across time, the front camera sees what a
side camera will see a moment later, which is the *temporal* overlap of a rig whose cameras barely overlap at any
single instant.

A ray of another sensor overlaps camera c when its surface point lies in a voxel of c's visibility grid: for a
LiDAR ray the measured end point, for a camera ray the first occupied voxel along it (`camera_surface_points`).
Grids are built once from the initial poses (they are not differentiable and need not be: they select rays, the
rendering gives the gradients).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from drivepose.nerf.occupancy import OccupancyGrid


@dataclass
class CameraViews:
    """One camera's images of a subsequence: its model and `T_local_from_camera` of every image (float64)."""

    name: str
    camera: object  # drivepose.geometry.camera.CameraModel
    T_local_from_camera: np.ndarray  # (n_images, 4, 4)


class VisibilityGrid:
    """Boolean voxels (the occupancy grid's layout) seen by one sensor; `contains` looks points up on the device."""

    def __init__(self, visible: np.ndarray, bbox_min: torch.Tensor, voxel_size: float, device: torch.device | str):
        self.visible = np.asarray(visible, dtype=bool)
        self.bbox_min = bbox_min.to(device)
        self.voxel_size = float(voxel_size)
        # grid_sample wants (1, 1, Z, Y, X): the same nearest lookup as the occupancy grid's
        self._volume = torch.as_tensor(self.visible, dtype=torch.float32).permute(2, 1, 0)[None, None].contiguous() \
            .to(device)
        self._extent = torch.tensor(self.visible.shape, dtype=torch.float32, device=device) * self.voxel_size

    @property
    def n_visible(self) -> int:
        return int(self.visible.sum())

    def contains(self, points: torch.Tensor) -> torch.Tensor:
        """(..., 3) local points -> (...,) bool: inside a visible voxel (False outside the grid)."""
        shape = points.shape[:-1]
        u = (points.reshape(1, 1, -1, 1, 3) - self.bbox_min) / self._extent * 2.0 - 1.0
        v = F.grid_sample(self._volume, u, mode="nearest", padding_mode="zeros", align_corners=False)
        return v.reshape(shape) > 0.5


def _stride_pixels(camera, stride_px: int) -> np.ndarray:
    return camera.pixel_centers(stride=max(1, int(stride_px)))


def _unit_rays(camera, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions (N, 3) of pixels and which pixels have one (a `mei` image has none outside its
    circle; those get the optical axis)."""
    dirs = camera.unproject(uv)
    has_ray = np.isfinite(dirs).all(axis=1)
    dirs = np.where(has_ray[:, None], dirs, [0.0, 0.0, 1.0])
    return dirs / np.linalg.norm(dirs, axis=1, keepdims=True), has_ray


def depth_maps(occupancy: OccupancyGrid, views: CameraViews, stride_px: int, near_m: float, far_m: float,
               device: torch.device | str) -> tuple[np.ndarray, np.ndarray]:
    """Per image, the distance along every `stride_px`-th pixel's ray to the first occupied voxel (inf: nothing
    hit): (n_images, rows, cols); and those pixels' unit ray directions in the camera frame, (rows * cols, 3)."""
    cam = views.camera
    uv = _stride_pixels(cam, stride_px)
    dirs, has_ray = _unit_rays(cam, uv)
    rows = len(range(0, cam.height, max(1, int(stride_px))))
    cols = len(range(0, cam.width, max(1, int(stride_px))))
    d_cam = torch.as_tensor(dirs, dtype=torch.float32, device=device)
    has_ray_t = torch.as_tensor(has_ray, device=device)
    out = np.full((len(views.T_local_from_camera), rows, cols), np.inf)
    for i, T in enumerate(views.T_local_from_camera):
        Tt = torch.as_tensor(T, dtype=torch.float32, device=device)
        o = Tt[:3, 3].expand(len(d_cam), 3)
        d = d_cam @ Tt[:3, :3].T
        t_hit, _, hit = occupancy.first_hit(o, d, near_m, far_m)
        t = torch.where(hit & has_ray_t, t_hit, torch.full_like(t_hit, float("inf")))
        out[i] = t.cpu().numpy().astype(np.float64).reshape(rows, cols)
    return out, dirs


def occupied_centres(occupancy: OccupancyGrid) -> tuple[np.ndarray, np.ndarray]:
    """Integer indices (M, 3) and local centres (M, 3, float64) of the occupied voxels."""
    idx = occupancy.occupied.nonzero().cpu().numpy()
    centres = occupancy.bbox_min.cpu().numpy().astype(np.float64) + (idx + 0.5) * occupancy.voxel_size
    return idx, centres


def visibility_grid(occupancy: OccupancyGrid, views: CameraViews, stride_px: int = 4, near_m: float = 0.3,
                    far_m: float = 60.0, tolerance_m: float = 0.4, device: torch.device | str = "cpu",
                    chunk: int = 200_000) -> VisibilityGrid:
    """The occupied voxels `views`' camera saw in at least one of its images (module docstring)."""
    cam = views.camera
    step = max(1, int(stride_px))
    depth, _ = depth_maps(occupancy, views, step, near_m, far_m, device)
    idx, centres = occupied_centres(occupancy)
    visible = np.zeros(len(centres), dtype=bool)
    # normalised image coordinates far outside the image are dropped before distortion (its polynomial folds over)
    K = cam.K
    x_lim = 2.0 * max(abs(-0.5 - K[0, 2]), abs(cam.width - 0.5 - K[0, 2])) / K[0, 0]
    y_lim = 2.0 * max(abs(-0.5 - K[1, 2]), abs(cam.height - 0.5 - K[1, 2])) / K[1, 1]
    for i, T in enumerate(views.T_local_from_camera):
        T_camera_from_local = np.linalg.inv(T)
        for a in range(0, len(centres), chunk):
            todo = ~visible[a:a + chunk]
            if not todo.any():
                continue
            sel = np.nonzero(todo)[0] + a
            p = centres[sel] @ T_camera_from_local[:3, :3].T + T_camera_from_local[:3, 3]
            z = p[:, 2]
            r = np.linalg.norm(p, axis=1)
            if cam.has_unit_z_rays:
                ok = (z > near_m) & (r <= far_m)
                xy = p[:, :2] / np.where(ok, z, 1.0)[:, None]
                ok &= (np.abs(xy[:, 0]) <= x_lim) & (np.abs(xy[:, 1]) <= y_lim)
            else:  # `mei`: sees past 90°; its own domain replaces the box in normalised coordinates
                ok = (r > near_m) & (r <= far_m) & cam.project(p)[1]
            if not ok.any():
                continue
            uv, _ = cam.project(p[ok])
            inside = cam.in_image(uv)
            k = np.nonzero(ok)[0][inside]
            col = np.clip(np.rint(uv[inside, 0] / step).astype(np.int64), 0, depth.shape[2] - 1)
            row = np.clip(np.rint(uv[inside, 1] / step).astype(np.int64), 0, depth.shape[1] - 1)
            seen = r[k] <= depth[i, row, col] + tolerance_m  # not behind the surface this image saw there
            visible[sel[k[seen]]] = True
    grid = np.zeros(occupancy.shape, dtype=bool)
    grid[idx[visible, 0], idx[visible, 1], idx[visible, 2]] = True
    return VisibilityGrid(grid, occupancy.bbox_min, occupancy.voxel_size, device)


def camera_surface_points(occupancy: OccupancyGrid, origins: torch.Tensor, dirs: torch.Tensor, near_m: float,
                          far_m: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Where camera rays meet the LiDAR surface (half a voxel into the first occupied voxel) and a hit mask."""
    with torch.no_grad():
        t_hit, t_end, hit = occupancy.first_hit(origins, dirs, near_m, far_m)
        t = torch.minimum(t_hit + 0.5 * occupancy.voxel_size, t_end)
        return origins + t[:, None] * dirs, hit


def camera_view_points(occupancy: OccupancyGrid, views: CameraViews, stride_px: int, near_m: float, far_m: float,
                       device: torch.device | str) -> torch.Tensor:
    """Surface points (P, 3) of the `stride_px`-th pixel rays of every image of a camera (rays that hit)."""
    uv = _stride_pixels(views.camera, stride_px)
    dirs, has_ray = _unit_rays(views.camera, uv)
    d_cam = torch.as_tensor(dirs[has_ray], dtype=torch.float32, device=device)
    out = []
    for T in views.T_local_from_camera:
        Tt = torch.as_tensor(T, dtype=torch.float32, device=device)
        p, hit = camera_surface_points(occupancy, Tt[:3, 3].expand(len(d_cam), 3), d_cam @ Tt[:3, :3].T, near_m,
                                       far_m)
        out.append(p[hit])
    return torch.cat(out) if out else torch.zeros(0, 3, device=device)


def overlap_fraction(grid: VisibilityGrid, points: torch.Tensor) -> float:
    """Fraction of `points` (a sensor's surface points) inside `grid` (0 when there are none)."""
    if len(points) == 0:
        return 0.0
    return float(grid.contains(points).float().mean())


def overlap_matrix(grids: dict[str, VisibilityGrid], sensor_points: dict[str, torch.Tensor]
                   ) -> dict[str, dict[str, float]]:
    """{field camera: {sensor: fraction of the sensor's surface points the camera saw}}, diagonal included."""
    return {c: {s: round(overlap_fraction(g, p), 4) for s, p in sensor_points.items()} for c, g in grids.items()}


def subsample(points: torch.Tensor, n: int, seed: int = 0) -> torch.Tensor:
    """At most n of `points`, a fixed random choice (the overlap statistics need no more)."""
    if len(points) <= n:
        return points
    g = torch.Generator().manual_seed(seed)
    return points[torch.randperm(len(points), generator=g)[:n].to(points.device)]


__all__ = ["CameraViews", "VisibilityGrid", "camera_surface_points", "camera_view_points", "depth_maps",
           "occupied_centres", "overlap_fraction", "overlap_matrix", "subsample", "visibility_grid"]

