"""LiDAR-anchored photometric alignment of the camera extrinsics: the stage before the neural-field stages.

Why it exists (docs/experiments.md, "Calibration schedule"): started 2 deg / 20 cm off, the neural field paints
the images with the wrong extrinsics long before the poses have moved (co-adaptation), and the joint optimisation
plateaus at ~0.6-0.8 deg. This stage fits no field, so nothing can co-adapt: the geometry is the LiDAR's own (the
scans accumulated with the initial trajectory: the reference LiDAR fixes the gauge, as in the field stages) and
each camera's `E_cor` is moved so that every LiDAR point has the same colour in every image that sees it
(multi-view photometric consistency, within a camera over time and across cameras where they overlap), coarse to
fine over a Gaussian image pyramid so the basin is as wide as the blur. The neural-field stages then start from
there. The refinement after stage 2 runs it again with the refined trajectory, which it may move too.

Hand-written because no maintained library does targetless LiDAR-camera photometric calibration on a rig in
torch; the pieces it uses are drivepose's own (occupancy ray march for visibility, torch SE(3), `grid_sample`).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from drivepose.geometry import se3_torch

from .data import SubsequenceData, blur_images
from .occupancy import OccupancyGrid
from .pose import (
    ExtrinsicCorrection,
    compose_sensor_poses,
    image_capture_tau,
    image_capture_time_s,
    image_rig_poses,
    line_motion,
    sweep_points,
)


@dataclass
class PhotometricSettings:
    solver: str = "adam"  # adam | lbfgs
    iterations: int = 400  # solver iterations in all, split evenly over the pyramid levels
    blur_px: tuple[float, ...] = (4.0, 2.0, 1.0, 0.5)  # Gaussian sigma of each level, coarse to fine
    lr: float = 0.1  # Adam learning rate of E_cor (units), cosine-decayed to lr / 10 within each level
    max_points: int = 30000  # LiDAR points per subsequence (voxel-downsampled, then a random subset)
    voxel_m: float = 0.1  # one point per voxel of this size: even spatial coverage
    min_depth_m: float = 1.0
    max_depth_m: float = 40.0  # far points move < 0.1 px for a few cm of translation: little signal, more noise
    border_px: float = 2.0  # projections this close to the image border are not used
    visibility_tol_m: float = 0.3  # a point is visible where it lies in the occupied run the camera ray meets first
    # Observations whose ray meets the point's surface this close to edge-on (|cos| of the ray and the surface normal
    # below this) are not used: a car roof or a ledge near the camera's height, seen from a LiDAR mounted higher,
    # shows in the image as a sliver whose colour changes with the camera's height (docs/experiments.md, "Stage 0's
    # bias"). 0 keeps them.
    min_incidence_cos: float = 0.0
    # Points whose neighbourhood is not a plane (surface variation: smallest eigenvalue of the neighbours'
    # covariance over their sum; 0 on a plane, 1/3 for isotropic scatter) are not drawn: edges, corners and
    # foliage, whose colour in an image depends on which of their surfaces the camera sees (the same study). 1 keeps
    # every point.
    max_surface_variation: float = 1.0
    # > 0: observations are taken this far inside the image at each visibility update and kept until the next one
    # however a pose step moves them (a fixed set: the loss cannot improve by dropping observations); 0: an
    # observation a step moves out of the image leaves the loss.
    view_margin_px: float = 0.0
    normal_neighbours: int = 16  # LiDAR points (of the drawn ones) each normal and surface variation is fitted to
    robust_scale: float = 0.1  # Cauchy scale of the colour residuals (colours in 0..1): occlusion errors, edges
    min_observations: int = 3  # points seen by fewer images are dropped
    time_window_s: float = 1.0  # a point is compared across the images within this time of its scan
    visibility_every: int = 2  # pyramid levels between two visibility (occlusion) updates
    interpolation: str = "bilinear"  # ablation: grid_sample mode of the colour reads (bilinear | bicubic)
    rotation_only: bool = False  # ablation: the translations stay where they start
    # The refinement only (a `trajectory` given): Adam rate (units) of T_cor's per-sample residuals, which then move
    # the cameras *and* the scans the points come from (a photometric bundle adjustment on the LiDAR points); 0 keeps
    # the trajectory fixed. `trajectory_prior` weighs the L2 pull of the residuals back to where they start (the
    # colour spread cannot see a rigid motion of everything: the gauge).
    trajectory_lr: float = 0.0
    trajectory_prior: float = 1e-3  # on the translation residuals
    trajectory_rotation_prior: float = 1e-3  # on the rotation residuals
    time_prior_weight: float = 1e-5  # L2 on the cameras' dt corrections (units), where time is calibrated
    calibrate_time: bool = True  # move the dt corrections too (where time is calibrated); False: they stay

    @classmethod
    def alignment(cls, config) -> PhotometricSettings:
        """Stage 0 (`config.photometric`): the initial trajectory, every pyramid level."""
        p = config.photometric
        return cls(solver=p.solver, iterations=p.iterations, blur_px=tuple(p.blur_px), lr=p.lr, max_points=p.points,
                   calibrate_time=p.calibrate_time, **cls._selection(config))

    @classmethod
    def refinement(cls, config) -> PhotometricSettings:
        """The refinement after stage 2 (`config.refine`): the fine levels, smaller steps, a trainable trajectory."""
        p, r = config.photometric, config.refine
        return cls(solver=p.solver, iterations=p.iterations, blur_px=tuple(r.blur_px), lr=p.lr * r.lr_scale,
                   max_points=r.points or p.points, trajectory_lr=r.trajectory_lr, trajectory_prior=r.trajectory_prior,
                   trajectory_rotation_prior=r.trajectory_rotation_prior, **cls._selection(config))

    @classmethod
    def acceptance(cls, config) -> PhotometricSettings:
        """The held-out test (`config.acceptance`): the refinement's finest level, its own number of points."""
        return cls(blur_px=(float(config.refine.blur_px[-1]),), max_points=config.acceptance.points,
                   **cls._selection(config))

    @staticmethod
    def _selection(config) -> dict:
        """The point and observation filters (`photometric` section), the same in every use."""
        p = config.photometric
        return {"max_surface_variation": p.max_surface_variation, "min_incidence_cos": p.min_incidence_cos,
                "view_margin_px": p.view_margin_px, "time_prior_weight": config.pose.time_prior_weight}


def project(points_camera: torch.Tensor, K: torch.Tensor, coeffs: torch.Tensor | None,
            xi: float | None = None) -> torch.Tensor:
    """Camera-frame points (N, 3) -> pixels (N, 2), OpenCV pinhole + radial-tangential (k1, k2, p1, p2, k3); with
    `xi`, the `mei` model (`CameraModel`): the plane point is (x, y) / (z + xi |X|). Differentiable; the caller
    keeps points in front (z > 0), where both are one to one."""
    if xi is None:
        xy = points_camera[:, :2] / points_camera[:, 2:3].clamp(min=1e-6)
    else:
        denom = points_camera[:, 2:3] + xi * points_camera.norm(dim=1, keepdim=True)
        xy = points_camera[:, :2] / denom.clamp(min=1e-6)
    if coeffs is not None:
        k1, k2, p1, p2, k3 = coeffs
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xy = torch.stack([x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                          y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y], dim=1)
    return torch.stack([K[0, 0] * xy[:, 0] + K[0, 1] * xy[:, 1] + K[0, 2], K[1, 1] * xy[:, 1] + K[1, 2]], dim=1)


class PhotometricProblem:
    """The LiDAR points, image pyramid and visibility of one subsequence."""

    def __init__(self, data: SubsequenceData, occupancy: OccupancyGrid, settings: PhotometricSettings, seed: int,
                 trajectory=None, exclude_rows: np.ndarray | None = None):
        """`trajectory`: a `TrajectoryCorrection` (T_cor) to apply to the cameras and to the scans the LiDAR points
        come from (the refinement after stage 2); None = the initial trajectory. `exclude_rows`: LiDAR returns
        (rows of `data.points_local`) whose voxels are not drawn (the held-out test of `acceptance.py`)."""
        self.data, self.s = data, settings
        dev = data.device
        self.image_T_cor = torch.eye(4, device=dev).expand(data.n_images, 4, 4)  # T_cor = identity unless given
        points_local = data.points_local
        rays_lidar = data.lidar_dirs * data.lidar_ranges[:, None]  # every LiDAR return in its LiDAR's frame
        # The trajectory moves in this problem only where its residuals are trained (`trajectory_lr` > 0).
        self.trajectory = trajectory if (trajectory is not None and settings.trajectory_lr > 0
                                         and trajectory.residuals is not None) else None
        if trajectory is not None:
            with torch.no_grad():
                self.image_T_cor = trajectory.T_rig_from_corrected(data.image_tau)
                points_local = scan_points(data, trajectory, data.lidar_scan, rays_lidar, data.lidar_time_s
                                           ).double().cpu().numpy()
            occupancy = occupancy.rebuilt(points_local)
        self.occupancy = occupancy
        self.motion_trajectory = trajectory  # T_cor of rolling-shutter lines and sweep points (None: identity)
        # Each point keeps the time of the scan it came from and is only compared across images within
        # `time_window_s` of it: the initial trajectory's drift then moves a point and the cameras that see it
        # together (a point from the earliest scan seen by a much later image would carry the drift in between
        # into the colour comparison and bias the extrinsic).
        scan_time_s = point_times_s(data)
        pick = _spread_points(points_local, scan_time_s, settings.voxel_m, settings.time_window_s,
                              settings.max_points, seed, exclude_rows)
        self.drawn = pick  # the draw (what the acceptance test replays), before the planarity filter
        normals = np.full((len(pick), 3), np.nan)  # no fitted surface: every observation passes `not_edge_on`
        if settings.max_surface_variation < 1 or settings.min_incidence_cos > 0:
            normals, variation = surface_normals(points_local[pick], settings.normal_neighbours)
            planar = variation <= settings.max_surface_variation
            if planar.any():
                pick, normals = pick[planar], normals[planar]
        self.pick = pick  # rows of data.points_local
        self.points = torch.as_tensor(points_local[pick], dtype=torch.float32, device=dev)
        self.normals = torch.as_tensor(normals, dtype=torch.float32, device=dev)
        if self.trajectory is not None:  # a moving trajectory moves each point with its scan
            pick_t = torch.as_tensor(pick, device=dev)
            self.point_scan, self.point_ray = data.lidar_scan[pick_t], rays_lidar[pick_t]
            self.point_ray_time = None if data.lidar_time_s is None else data.lidar_time_s[pick_t]
            self.residuals_start = self.trajectory.residuals.detach().clone()
            self.prior_weight = torch.tensor([settings.trajectory_prior] * 3 + [settings.trajectory_rotation_prior] * 3,
                                             device=dev)
            self.trajectory.mlp.requires_grad_(False)  # only the per-sample residuals move
        self.point_time_s = torch.as_tensor(scan_time_s[pick], dtype=torch.float32, device=dev)
        self.image_time_s = torch.as_tensor((data.image_timestamps_ns - data.t0_ns) * 1e-9, dtype=torch.float32,
                                            device=dev)
        self.K = [torch.as_tensor(m.K, dtype=torch.float32, device=dev) for m in data.camera_models]
        self.coeffs = [torch.as_tensor(m.coeffs, dtype=torch.float32, device=dev) if any(m.coeffs) else None
                       for m in data.camera_models]
        self.xi = [m.xi if m.model == "mei" else None for m in data.camera_models]
        self.valid_atlas = torch.from_numpy(data._valid_canvas).float()[None, None].to(dev)
        self._image_size = torch.as_tensor(data.camera_size or [(1, 1)], dtype=torch.float32, device=dev)
        self._atlas_sigma: float | None = None  # the pyramid level `atlas` holds (built on first use)
        self._atlas: torch.Tensor | None = None
        self.pairs = torch.zeros(0, 2, dtype=torch.int64, device=dev)  # (point, image) observations

    def atlas(self, sigma: float) -> torch.Tensor:
        """(1, 3, canvas rows, W) every image at blur `sigma` in the data's canvas (images stacked vertically), so
        one grid_sample call reads any pixel of any image (bilinear, differentiable in the pixel position; reads
        are clamped to their image, so none blends in its neighbour). One level is held at a time, built when the
        loss first asks for it: the levels are used one after the other, and a float level of a long subsequence is
        gigabytes (4 bytes x 3 colours per pixel)."""
        sigma = float(sigma)
        if sigma != self._atlas_sigma:
            self._atlas = None  # release the previous level before the next one is built
            d = self.data
            level = torch.empty(3, d.canvas_rows, d.W)
            for r0, r1, img, valid in d.image_chunks():  # one float copy of a few images at a time
                img = img / 255.0
                if sigma > 0:
                    img = blur_images(img, valid, sigma)
                level[:, r0:r1] = img.permute(1, 0, 2, 3).reshape(3, r1 - r0, d.W)
            self._atlas, self._atlas_sigma = level[None].to(d.device), sigma
        return self._atlas

    def current_points(self) -> torch.Tensor:
        """(N, 3) the points at the current trajectory (fixed unless the trajectory is trained)."""
        if self.trajectory is None:
            return self.points
        return scan_points(self.data, self.trajectory, self.point_scan, self.point_ray, self.point_ray_time)

    def trajectory_prior(self) -> torch.Tensor:
        """Weighted mean squared change (units) of the trained residuals: pins the gauge the colours cannot see."""
        if self.trajectory is None:
            return torch.zeros((), device=self.points.device)
        return (self.prior_weight * (self.trajectory.residuals - self.residuals_start) ** 2).mean()

    def camera_poses(self, extrinsic: ExtrinsicCorrection, group: int) -> torch.Tensor:
        """(n_images, 4, 4) T_local_from_camera with the current E_cor (and T_cor, if given)."""
        d = self.data
        E_cor = extrinsic.T_sensor_from_corrected(d.cameras, group)[d.image_sensor]
        return compose_sensor_poses(image_rig_poses(d, extrinsic, group), self._image_T_cor(extrinsic, group),
                                    d.T_rig_from_camera[d.image_sensor], E_cor)

    def _image_T_cor(self, extrinsic: ExtrinsicCorrection, group: int) -> torch.Tensor:
        """(n_images, 4, 4) T_cor at each image's capture time: the fixed trajectory's, computed once, unless the
        trajectory is trained or dt is calibrated (the capture times move)."""
        trajectory = self.trajectory if self.trajectory is not None else self.motion_trajectory
        if trajectory is None or (self.trajectory is None and extrinsic.time_params is None):
            return self.image_T_cor
        return trajectory.T_rig_from_corrected(image_capture_tau(self.data, extrinsic, group))

    def _project_pairs(self, T_local_from_camera: torch.Tensor, point: torch.Tensor, image: torch.Tensor,
                       points: torch.Tensor | None = None, margin_px: float = 0.0,
                       frame_time_s: torch.Tensor | None = None):
        """Pixels (N, 2), depth (N,) and in-image mask (N,) of point `point` (of `points`, default the fixed
        ones) in image `image`; in the image means `border_px` + `margin_px` inside it. A rolling-shutter camera
        sees a point with the pose of the line it falls on: projected with the image's pose, then once more with
        the pose of that line's time (`frame_time_s`: the images' capture times, default without dt correction)."""
        d = self.data
        points = self.points if points is None else points
        T_camera_from_local = se3_torch.inverse(T_local_from_camera)[image]
        uv, z, inside = self._project_with(T_camera_from_local, points[point], image, margin_px)
        if d.rolling_shutter:
            frame_time = (d.image_time_s if frame_time_s is None else frame_time_s).detach()
            line_s = d.line_times_s(d.image_sensor[image], uv[:, 0].detach(), uv[:, 1].detach())
            seen = line_motion(d, self.motion_trajectory, frame_time, image).undo(line_s, points[point])
            uv, z, inside = self._project_with(T_camera_from_local, seen, image, margin_px)
        return uv, z, inside

    def _project_with(self, T_camera_from_local: torch.Tensor, points: torch.Tensor, image: torch.Tensor,
                      margin_px: float):
        """`_project_pairs` with one camera pose per pair."""
        d = self.data
        T = T_camera_from_local
        p = (T[:, :3, :3] @ points[:, :, None])[:, :, 0] + T[:, :3, 3]
        sensor = d.image_sensor[image]
        uv = torch.empty(len(points), 2, device=p.device, dtype=p.dtype)
        inside = torch.zeros(len(points), dtype=torch.bool, device=p.device)
        b = self.s.border_px + margin_px
        for ci in range(len(d.cameras)):
            m = sensor == ci
            if bool(m.any()):
                uv_c = project(p[m], self.K[ci], self.coeffs[ci], self.xi[ci])
                uv = uv.index_put((m.nonzero(as_tuple=True)[0],), uv_c)
                h, w = d.camera_size[ci]
                inside[m] = (uv_c[:, 0] >= b) & (uv_c[:, 0] <= w - 1 - b) & (uv_c[:, 1] >= b) & \
                            (uv_c[:, 1] <= h - 1 - b)
        z = p[:, 2]
        inside &= (z >= self.s.min_depth_m) & (z <= self.s.max_depth_m)
        return uv, z, inside

    @torch.no_grad()
    def update_visibility(self, extrinsic: ExtrinsicCorrection, group: int) -> int:
        """Observations (point, image) at the current poses: in the image, not dynamic, not occluded."""
        d, s = self.data, self.s
        T = self.camera_poses(extrinsic, group)
        frame_time = image_capture_time_s(d, extrinsic, group)
        points = self.current_points()
        n_pts = len(points)
        pairs = []
        for k in range(d.n_images):
            # only points of scans within the time window can pair with this image: project those alone (the
            # window holds a few of a subsequence's seconds, so this is most of the work saved)
            near = ((self.point_time_s - self.image_time_s[k]).abs() <= s.time_window_s).nonzero(as_tuple=True)[0]
            if len(near) == 0:
                continue
            image = torch.full((len(near),), k, dtype=torch.int64, device=self.points.device)
            uv, z, inside = self._project_pairs(T, near, image, points, margin_px=s.view_margin_px,
                                                frame_time_s=frame_time)
            sel = inside.nonzero(as_tuple=True)[0]
            if len(sel) == 0:
                continue
            # not dynamic: the validity mask at the nearest pixel
            ok = self._sample(self.valid_atlas, uv[sel], image[sel], mode="nearest")[:, 0] > 0.5
            j = near[sel[ok]]
            # not occluded: the point lies in the first run of occupied voxels along the ray from the camera
            origin = T[k, :3, 3].expand(len(j), 3)
            ray = points[j] - origin
            dist = torch.linalg.vector_norm(ray, dim=1)
            direction = ray / dist[:, None]
            t_hit, t_end, hit = self.occupancy.first_hit(origin, direction, 0.1, s.max_depth_m * 1.5)
            seen = hit & (dist >= t_hit - s.visibility_tol_m) & (dist <= t_end + s.visibility_tol_m)
            if s.min_incidence_cos > 0:
                seen &= not_edge_on(direction, self.normals[j], s.min_incidence_cos)
            j = j[seen]
            pairs.append(torch.stack([j, image[: len(j)]], dim=1))
        pairs = torch.cat(pairs) if pairs else torch.zeros(0, 2, dtype=torch.int64, device=self.points.device)
        count = torch.bincount(pairs[:, 0], minlength=n_pts)
        self.pairs = pairs[count[pairs[:, 0]] >= s.min_observations]
        return len(self.pairs)

    def _sample(self, atlas: torch.Tensor, uv: torch.Tensor, image: torch.Tensor, mode: str = "bilinear"):
        """Values (N, C) of the atlas at pixel `uv` of image `image` (pixel centres at integers, OpenCV)."""
        d = self.data
        size = self._image_size[d.image_sensor[image]]  # (N, 2) height, width
        u = torch.minimum(uv[:, 0].clamp(min=0.0), size[:, 1] - 1)  # a read past the border: the border's colour
        v = torch.minimum(uv[:, 1].clamp(min=0.0), size[:, 0] - 1)
        gx = (u + 0.5) / d.W * 2.0 - 1.0
        gy = (v + d._row0[image].to(uv.dtype) + 0.5) / d.canvas_rows * 2.0 - 1.0
        grid = torch.stack([gx, gy], dim=1).view(1, 1, -1, 2)
        out = F.grid_sample(atlas, grid, mode=mode, padding_mode="border", align_corners=False)
        return out[0, :, 0].T

    def _robust_residuals(self, T_local_from_camera: torch.Tensor, points: torch.Tensor, sigma: float,
                          gain: torch.Tensor | None = None, bias: torch.Tensor | None = None, fixed: bool = False,
                          frame_time_s: torch.Tensor | None = None):
        """(point, Cauchy residual) of the observations in `self.pairs`: each colour against the mean colour of
        its point over its images (per-camera gain and bias applied where given). `fixed`: every observation (a
        read beyond the border takes the border's colour); otherwise those still in view."""
        point, image = self.pairs[:, 0], self.pairs[:, 1]
        uv, _, inside = self._project_pairs(T_local_from_camera, point, image, points, frame_time_s=frame_time_s)
        if not fixed:
            point, image, uv = point[inside], image[inside], uv[inside]  # a pose step can push a point out of view
        colour = self._sample(self.atlas(sigma), uv, image, mode=self.s.interpolation)
        if gain is not None:
            sensor = self.data.image_sensor[image]
            colour = colour * gain[sensor] + bias[sensor]
        n_pts = len(points)
        count = torch.bincount(point, minlength=n_pts).clamp(min=1).to(colour.dtype)
        mean = torch.zeros(n_pts, 3, device=colour.device).index_add(0, point, colour) / count[:, None]
        r = colour - mean[point]
        return point, torch.log1p((r * r).sum(1) / self.s.robust_scale ** 2)  # Cauchy

    def loss(self, extrinsic: ExtrinsicCorrection, group: int, sigma: float, gain: torch.Tensor,
             bias: torch.Tensor) -> tuple[torch.Tensor, int]:
        """Robust colour spread of every point over the images that see it (per-camera gain and bias applied)."""
        if len(self.pairs) == 0:
            return torch.zeros((), device=self.points.device), 0
        point, rho = self._robust_residuals(self.camera_poses(extrinsic, group), self.current_points(), sigma,
                                            gain, bias, fixed=self.s.view_margin_px > 0,
                                            frame_time_s=image_capture_time_s(self.data, extrinsic, group))
        return rho.mean(), len(point)

    def point_losses(self, T_local_from_camera: torch.Tensor, points: torch.Tensor, sigma: float) -> torch.Tensor:
        """(N_points,) each point's summed robust colour spread over its observations, for the given camera poses
        and point positions (the same rows as `self.points`)."""
        point, rho = self._robust_residuals(T_local_from_camera, points, sigma)
        return torch.zeros(len(points), device=rho.device, dtype=rho.dtype).index_add(0, point, rho)


def surface_normals(points: np.ndarray, neighbours: int) -> tuple[np.ndarray, np.ndarray]:
    """Principal-component surface of each point's `neighbours` nearest points: (N, 3) unit normals (sign
    arbitrary; the eigenvector of the covariance's smallest eigenvalue) and (N,) surface variation (that eigenvalue
    over their sum). Fewer than 3 points: NaN normals and variation 0 (kept, never filtered)."""
    from scipy.spatial import cKDTree

    n = len(points)
    k = min(int(neighbours), n)
    if k < 3:
        return np.full((n, 3), np.nan), np.zeros(n)
    _, idx = cKDTree(points).query(points, k=k)
    nb = np.asarray(points, dtype=np.float64)[idx]  # (N, k, 3)
    centred = nb - nb.mean(axis=1, keepdims=True)
    values, vectors = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred) / k)  # ascending eigenvalues
    return vectors[:, :, 0], values[:, 0] / np.maximum(values.sum(axis=1), 1e-12)


def not_edge_on(rays: torch.Tensor, normals: torch.Tensor, min_cos: float) -> torch.Tensor:
    """(N,) bool: unit `rays` (N, 3) meet the surfaces of `normals` (N, 3) at |cos| >= `min_cos`; a NaN normal
    (no fitted surface) passes."""
    cos = (rays * normals).sum(1).abs()
    return (cos >= min_cos) | ~torch.isfinite(cos)


def point_times_s(data: SubsequenceData) -> np.ndarray:
    """(N,) time (s from the subsequence start) of the scan each row of `data.points_local` comes from."""
    return (data.scan_timestamps_ns[data.lidar_scan.cpu().numpy()] - data.t0_ns) * 1e-9


def scan_points(data: SubsequenceData, trajectory, scan: torch.Tensor, ray: torch.Tensor,
                time_s: torch.Tensor | None = None, chunk: int = 200_000) -> torch.Tensor:
    """Local-frame positions (N, 3) of LiDAR rays `ray` (N, 3, LiDAR frame) of scans `scan` under `trajectory`;
    with `time_s` (N,: each ray's time in its sweep), each ray placed at its own time (the sweep deskewed with
    the current trajectory), `chunk` rays at a time."""
    T_scan = data.scan_T_local_from_rig @ trajectory.T_rig_from_corrected(data.scan_tau) @ \
        data.T_rig_from_lidar[data.scan_sensor]
    out = []
    for a in range(0, len(scan), chunk):
        T = T_scan[scan[a:a + chunk]]
        x = (T[:, :3, :3] @ ray[a:a + chunk, :, None])[:, :, 0] + T[:, :3, 3]
        out.append(x if time_s is None else sweep_points(data, trajectory, scan[a:a + chunk], time_s[a:a + chunk], x))
    return torch.cat(out) if out else ray.new_zeros(0, 3)


def _bucket_ids(key: np.ndarray) -> np.ndarray:
    """(N, D) integer bucket coordinates -> (N,) one integer per bucket (same buckets, same first rows). Why:
    `np.unique(axis=0)` sorts rows lexicographically and took 5-6 s per subsequence of the default preset, a 1-D
    unique of the raveled index well under a second."""
    k = key - key.min(axis=0)
    dims = k.max(axis=0) + 1
    if float(np.prod(dims.astype(np.float64))) >= 2.0 ** 62:  # cannot ravel into int64: unique rows instead
        return np.unique(key, axis=0, return_inverse=True)[1].reshape(-1)
    return np.ravel_multi_index(tuple(k.T), tuple(int(d) for d in dims))


def _spread_points(points: np.ndarray, time_s: np.ndarray, voxel_m: float, window_s: float, max_points: int,
                   seed: int, exclude_rows: np.ndarray | None = None) -> np.ndarray:
    """Indices of one point per (`voxel_m` voxel, `window_s` time bucket), then a random subset of `max_points`;
    no point of a bucket that holds one of `exclude_rows`."""
    key = np.concatenate([np.floor(points / voxel_m), np.floor(time_s / max(window_s, 1e-3))[:, None]], axis=1)
    _, first, inverse = np.unique(_bucket_ids(key.astype(np.int64)), return_index=True, return_inverse=True)
    if exclude_rows is not None and len(exclude_rows):
        keep = np.ones(len(first), bool)
        keep[inverse.reshape(-1)[np.asarray(exclude_rows)]] = False
        first = first[keep]
    pick = np.sort(first)
    if len(pick) > max_points:
        pick = np.sort(np.random.default_rng(seed).choice(pick, max_points, replace=False))
    return pick


def align_extrinsics(problems: list[PhotometricProblem], groups: list[int], extrinsic: ExtrinsicCorrection,
                     cameras: list[str], settings: PhotometricSettings, task=None) -> list[dict]:
    """Move the cameras' E_cor (in place) to minimise the colour spread; returns a log per level.

    `groups[i]` is the E_cor group of `problems[i]` (one shared group unless calibrating per subsequence). Only
    the cameras' corrections move; other sensors' (a second LiDAR) stay as they are.
    """
    device = extrinsic.params.device
    n_cam = len(cameras)
    # Only the cameras' rows move (Adam never moves a parameter whose gradient is always zero).
    moving = torch.zeros(extrinsic.params.shape[1], 6, device=device)
    for c in cameras:
        if c in extrinsic.index:
            moving[extrinsic.index[c]] = 1.0
    if settings.rotation_only:
        moving[:, :3] = 0.0
    # Per-camera colour gain / bias (exposure, white balance); the first camera is the colour reference.
    log_gain = torch.zeros(n_cam, 3, device=device, requires_grad=True)
    bias = torch.zeros(n_cam, 3, device=device, requires_grad=True)
    residuals = [pb.trajectory.residuals for pb in problems if pb.trajectory is not None]
    if residuals and settings.solver != "adam":
        raise ValueError("photometric: a trained trajectory needs solver adam")
    free = torch.ones(n_cam, 1, device=device)
    free[0] = 0.0

    def mask_gradients() -> None:
        """Only the cameras' E_cor move, and their dt only where this alignment calibrates time."""
        extrinsic.params.grad.mul_(moving)
        if not settings.calibrate_time and extrinsic.time_params is not None:
            extrinsic.time_params.grad = None

    start = time.perf_counter()
    levels = list(settings.blur_px)
    per_level = max(1, settings.iterations // max(1, len(levels)))
    log = []
    for level, sigma in enumerate(levels):
        # Occlusion barely changes with a pose change of a few degrees (leaving the image is checked at every step):
        # the ray march is the costly part, so visibility is refreshed every `visibility_every` levels.
        if level % max(1, settings.visibility_every) == 0:
            n_obs = sum(pb.update_visibility(extrinsic, g) for pb, g in zip(problems, groups))

        def objective() -> torch.Tensor:
            gain = torch.exp(log_gain * free)
            total, loss = 0, torch.zeros((), device=device)
            for pb, g in zip(problems, groups):
                part, m = pb.loss(extrinsic, g, sigma, gain, bias * free)
                loss = loss + part * m
                total += m
            prior = sum((pb.trajectory_prior() for pb in problems), torch.zeros((), device=device))
            return loss / max(total, 1) + prior + settings.time_prior_weight * extrinsic.time_prior()

        if settings.solver == "lbfgs":
            # Deterministic full-batch objective of ~40 parameters: quasi-Newton steps with a line search converge
            # in tens of evaluations where Adam's normalised steps need hundreds.
            opt = torch.optim.LBFGS([*extrinsic.pose_parameters(), log_gain, bias], lr=1.0, max_iter=per_level,
                                    history_size=20, line_search_fn="strong_wolfe", tolerance_grad=1e-9,
                                    tolerance_change=1e-12)

            def closure():
                opt.zero_grad(set_to_none=True)
                loss = objective()
                loss.backward()
                mask_gradients()
                if task is not None:
                    task.update(loss=float(loss.detach()), blur_px=sigma)
                return loss

            opt.step(closure)
            with torch.no_grad():
                loss = objective()
            if task is not None:
                task.advance(per_level)
        else:
            groups_ = [{"params": extrinsic.pose_parameters(), "lr": settings.lr},
                       {"params": [log_gain, bias], "lr": 0.01}]
            if residuals:
                groups_.append({"params": residuals, "lr": settings.trajectory_lr})
            opt = torch.optim.Adam(groups_)
            base_lrs = [g["lr"] for g in groups_]
            for it in range(per_level):
                f = 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * it / per_level))
                for gr, lr in zip(opt.param_groups, base_lrs):
                    gr["lr"] = lr * f
                loss = objective()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                mask_gradients()
                opt.step()
                if task is not None:
                    task.advance(1, loss=float(loss.detach()), blur_px=sigma)
        twists = (extrinsic.params.detach() * extrinsic.units).cpu().double()
        # metres and radians apart: one norm over both would mix units
        moved = [((pb.trajectory.residuals - pb.residuals_start).detach() * pb.trajectory.units).cpu()
                 for pb in problems if pb.trajectory is not None]
        moved_log = {"trajectory_max_change_cm": 100 * max(float(m[:, :3].norm(dim=1).max()) for m in moved),
                     "trajectory_max_change_deg": math.degrees(max(float(m[:, 3:].norm(dim=1).max()) for m in moved))
                     } if moved else {}
        log.append({"blur_px": sigma, "observations": int(n_obs), "loss": float(loss.detach()), **moved_log,
                    "corrections": extrinsic.magnitudes(),
                    **({"time_corrections_ms": extrinsic.time_corrections_ms()} if extrinsic.time_params is not None
                       else {}),
                    "time_s": round(time.perf_counter() - start, 2),  # as the field stages' logs
                    "twists": {c: [float(x) for x in twists[:, i].median(dim=0).values]
                               for c, i in extrinsic.index.items()}})
    if extrinsic.time_params is not None and log:
        log[-1]["time_offset_std_ms"] = time_offset_std_ms(problems, groups, extrinsic, cameras, levels[-1])
    for param in extrinsic.pose_parameters():
        param.grad = None
    for r in residuals:
        r.grad = None
    return log


@torch.no_grad()
def time_offset_std_ms(problems: list[PhotometricProblem], groups: list[int], extrinsic: ExtrinsicCorrection,
                       cameras: list[str], sigma: float, step_ms: float = 1.0) -> dict[str, float | None]:
    """Standard deviation (ms) of each camera's dt estimate: the sandwich (robust) estimate over the LiDAR points,
    var = sum_i g_i^2 / H^2, with g_i each point's loss slope in dt and H the summed curvature, both from central
    differences of `step_ms`. Points are taken as independent, which their shared surfaces are not: a lower bound."""
    out = {}
    h = step_ms * 1e-3 / extrinsic.time_unit_s  # the step in parameter units
    used = [(pb, g) for pb, g in zip(problems, groups) if len(pb.pairs)]

    def point_losses(pb: PhotometricProblem, g: int) -> torch.Tensor:
        return pb.point_losses(pb.camera_poses(extrinsic, g), pb.current_points(), sigma).double()

    centre = [point_losses(pb, g) for pb, g in used]  # at the estimate: the same for every camera
    for cam in cameras:
        if cam not in extrinsic.time_index:
            continue
        i = extrinsic.time_index[cam]
        slopes, curvature = [], 0.0
        for (pb, g), at_estimate in zip(used, centre):
            start = extrinsic.time_params[g, i].clone()
            extrinsic.time_params[g, i] = start - h
            before = point_losses(pb, g)
            extrinsic.time_params[g, i] = start + h
            after = point_losses(pb, g)
            extrinsic.time_params[g, i] = start
            slopes.append((after - before) / (2 * step_ms))
            curvature += float((after - 2 * at_estimate + before).sum()) / step_ms ** 2
        if slopes and curvature > 0:
            out[cam] = math.sqrt(float(torch.cat(slopes).pow(2).sum())) / curvature
        else:
            out[cam] = None  # no curvature: the images do not constrain this camera's time
    return out
