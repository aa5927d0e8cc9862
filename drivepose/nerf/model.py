"""One subsequence's learnable state (field, sky, `T_cor`) and how it renders camera and LiDAR rays."""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from .data import SubsequenceData
from .field import SkyModel, TriplaneField
from .losses import depth_l1_loss, expected_depth, line_of_sight_loss, photometric_loss
from .occupancy import OccupancyGrid
from .pose import (
    ExtrinsicCorrection,
    TrajectoryCorrection,
    compose_sensor_poses,
    image_capture_tau,
    image_rig_poses,
    line_motion,
    sweep_motion,
)
from .render import composite_weights, stratified_samples


def field_box(data: SubsequenceData, config) -> tuple[np.ndarray, np.ndarray]:
    """The local box of a subsequence's field and occupancy grid."""
    return data.bounding_box(margin_m=1.0, max_distance_m=config.sampling.far_m)


def occupancy_of(data: SubsequenceData, config, box: tuple[np.ndarray, np.ndarray] | None = None) -> OccupancyGrid:
    """The LiDAR occupancy grid of a subsequence over `box` (default: `field_box`)."""
    lo, hi = box if box is not None else field_box(data, config)
    s = config.sampling
    return OccupancyGrid(data.points_local, lo, hi, s.occupancy_voxel_m, s.occupancy_dilation, device=data.device)


class SubsequenceModel(nn.Module):
    """Field + sky + trajectory correction of one subsequence; `data` and `occupancy` are rebuilt, not saved."""

    def __init__(self, data: SubsequenceData, config, seed: int):
        super().__init__()
        self.data = data
        lo, hi = field_box(data, config)
        self.occupancy = occupancy_of(data, config, (lo, hi))
        n_app = max(1, len(data.cameras))

        f, p = config.field, config.pose

        def make_field(field_seed: int) -> TriplaneField:
            return TriplaneField(lo, hi, f.cell_sizes_m, f.plane_channels, f.max_plane_resolution, f.hidden,
                                 f.geo_features, n_app, f.appearance_dim, f.plane_combine, f.density_bias,
                                 seed=field_seed, appearance=f.appearance)

        self._make_field = make_field
        self._make_sky = lambda: SkyModel(n_app, f.appearance_dim)
        self.field = make_field(seed)
        self.sky = self._make_sky()
        self.trajectory = TrajectoryCorrection(data.knot_tau, p.trajectory_frequencies, p.trajectory_hidden,
                                               p.trajectory_layers, p.translation_unit_m,
                                               p.trajectory_rotation_unit_rad, p.trajectory_residuals)
        self.sampling = config.sampling

    def reset_field(self, seed: int) -> None:
        """Re-initialise the field and the sky in place (optimizers keep their parameter references): a new round
        of calibration starts from a field that has not painted the images with the previous, wrong poses."""
        torch.manual_seed(seed)  # the decoders' default initialisation draws from the global generator
        with torch.no_grad():
            self.field.load_state_dict(self._make_field(seed).state_dict())
            self.sky.load_state_dict(self._make_sky().state_dict())

    # --- poses ----------------------------------------------------------------------------------------------
    def camera_poses(self, extrinsic: ExtrinsicCorrection, group: int = 0,
                     trajectory_gradient: bool = True) -> torch.Tensor:
        """(n_images, 4, 4) T_local_from_camera of every image of the subsequence.

        Without `trajectory_gradient`, camera rays do not move T_cor (it follows the LiDAR alone), so a camera's
        misalignment must be explained by its own E_cor rather than by bending the trajectory.
        """
        d = self.data
        T_cor = self.trajectory.T_rig_from_corrected(image_capture_tau(d, extrinsic, group))
        if not trajectory_gradient:
            T_cor = T_cor.detach()
        E_cor = extrinsic.T_sensor_from_corrected(d.cameras, group)[d.image_sensor]
        return compose_sensor_poses(image_rig_poses(d, extrinsic, group), T_cor, d.T_rig_from_camera[d.image_sensor],
                                    E_cor)

    def camera_ray_poses(self, T_local_from_camera: torch.Tensor, batch: dict) -> torch.Tensor:
        """(N, 4, 4) the pose of each camera ray of `batch`: its image's pose (`camera_poses`), moved to the
        ray's line time where the camera has a rolling shutter (`batch['line_s']`). The motion over a line's time is
        taken from the image's stamp plus its initial offset (a dt correction of a few ms changes it by far less
        than the line's own motion)."""
        T = T_local_from_camera[batch["image"]]
        if "line_s" not in batch:
            return T
        return line_motion(self.data, self.trajectory, self.data.image_time_s, batch["image"]).at(batch["line_s"]) @ T

    def lidar_ray_poses(self, T_local_from_lidar: torch.Tensor, batch: dict) -> torch.Tensor:
        """(N, 4, 4) the pose of each LiDAR ray of `batch`: its scan's pose (`lidar_poses`), moved to the ray's
        own time in a sweep that is not motion-compensated (`batch['time_s']`), on the current trajectory."""
        T = T_local_from_lidar[batch["scan"]]
        if "time_s" not in batch:
            return T
        return sweep_motion(self.data, self.trajectory, batch["scan"], batch["time_s"]) @ T

    def lidar_poses(self, extrinsic: ExtrinsicCorrection, group: int = 0) -> torch.Tensor:
        """(n_scans, 4, 4) T_local_from_lidar of every scan (the reference LiDAR has no E_cor)."""
        d = self.data
        T_cor = self.trajectory.T_rig_from_corrected(d.scan_tau)
        E_cor = extrinsic.T_sensor_from_corrected(d.lidars, group)[d.scan_sensor]
        return compose_sensor_poses(d.scan_T_local_from_rig, T_cor, d.T_rig_from_lidar[d.scan_sensor], E_cor)

    # --- rendering ------------------------------------------------------------------------------------------
    def render_camera(self, dirs_camera: torch.Tensor, sensor: torch.Tensor, T_local_from_camera: torch.Tensor,
                      generator: torch.Generator, field: nn.Module | None = None, sky: nn.Module | None = None
                      ) -> dict[str, torch.Tensor]:
        """Colour of camera rays: unit directions (N, 3) in each ray's camera frame, camera sensor indices (N,),
        poses (N, 4, 4). Returns rgb (N, 3), expected depth along the ray (N,; inf for sky) and hit (N,) bool.
        `field` / `sky` render through other modules than this model's own (SOAC's per-camera fields)."""
        s = self.sampling
        field = self.field if field is None else field
        sky_model = self.sky if sky is None else sky
        T = T_local_from_camera
        origins = T[:, :3, 3]
        dirs = (T[:, :3, :3] @ dirs_camera[:, :, None])[:, :, 0]
        t_hit, t_end, hit = self.occupancy.first_hit(origins.detach(), dirs.detach(), s.near_m, s.far_m)
        sky = sky_model(dirs.detach(), sensor)  # the sky does not move with the pose: no pose gradient
        rgb = sky
        depth = torch.full_like(t_hit, math.inf)
        n_hit = int(hit.sum())
        if n_hit:
            o, d, th, te = origins[hit], dirs[hit], t_hit[hit], t_end[hit]
            t, delta = stratified_samples((th - s.surface_before_m).clamp(min=s.near_m), te + s.surface_after_m,
                                          s.camera_samples, generator)
            x = o[:, None, :] + t[:, :, None] * d[:, None, :]
            app = sensor[hit][:, None].expand(-1, s.camera_samples).reshape(-1)
            sigma, colour = field(x.reshape(-1, 3), app)
            w, left = composite_weights(sigma.view(n_hit, -1), delta)
            rgb_hit = (w[:, :, None] * colour.view(n_hit, -1, 3)).sum(1) + left[:, None] * sky[hit]
            rgb = rgb.index_put((hit.nonzero(as_tuple=True)[0],), rgb_hit)
            depth = depth.index_put((hit.nonzero(as_tuple=True)[0],), expected_depth(w, t, te + s.surface_after_m,
                                                                                      left).to(depth.dtype))
        return {"rgb": rgb, "depth": depth, "hit": hit}

    def camera_loss(self, batch: dict, T_local_from_camera: torch.Tensor, generator: torch.Generator
                    ) -> tuple[torch.Tensor, dict]:
        out = self.render_camera(batch["dirs"], batch["sensor"], self.camera_ray_poses(T_local_from_camera, batch),
                                 generator)
        loss = photometric_loss(out["rgb"], batch["rgb"])
        return loss, {"rgb_mse": loss.detach(), "hit_fraction": out["hit"].float().mean()}

    def lidar_loss(self, batch: dict, T_local_from_lidar: torch.Tensor, generator: torch.Generator,
                   los_eps: float, field: nn.Module | None = None) -> tuple[torch.Tensor, torch.Tensor, dict]:
        s = self.sampling
        field = self.field if field is None else field
        T = self.lidar_ray_poses(T_local_from_lidar, batch)
        origins = T[:, :3, 3]
        dirs = (T[:, :3, :3] @ batch["dirs"][:, :, None])[:, :, 0]
        r = batch["ranges"]
        a = (r - s.lidar_window_m).clamp(min=s.near_m + 1e-2)
        t_free, d_free = stratified_samples(torch.full_like(r, s.near_m), a, s.lidar_free_samples, generator)
        t_surf, d_surf = stratified_samples(a, r + s.lidar_window_m, s.lidar_surface_samples, generator)
        t = torch.cat([t_free, t_surf], dim=1)
        delta = torch.cat([d_free, d_surf], dim=1)
        x = origins[:, None, :] + t[:, :, None] * dirs[:, None, :]
        sigma, _ = field(x.reshape(-1, 3))
        w, left = composite_weights(sigma.view(len(r), -1), delta)
        depth = expected_depth(w, t, r + s.lidar_window_m, left)
        l_depth = depth_l1_loss(depth, r)
        l_los = line_of_sight_loss(w, t, r, los_eps)
        return l_depth, l_los, {"depth_l1": l_depth.detach(), "los": l_los.detach()}
