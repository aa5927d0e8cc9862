"""A subsequence's scene field rendered from camera rays alone: no LiDAR occupancy grid, no LiDAR loss.

Same field (`TriplaneField`) and sky (`SkyModel`) as MOISST's `SubsequenceModel`, same compositing
(`render.composite_weights`); what changes is where the samples go (`proposal.proposal_edges`: density-only
passes of the field itself, then importance resampling) and the field's box, which comes from the camera positions
(`camera_box`) rather than the LiDAR points. `SubsequenceData` still loads the LiDAR (the reference sensor defines
the local frame); this model never reads its points.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from torch import nn

from drivepose.nerf.data import SubsequenceData
from drivepose.nerf.field import SkyModel, TriplaneField
from drivepose.nerf.losses import expected_depth
from drivepose.nerf.proposal import box_intersection, midpoints, normalised_spacing, proposal_edges
from drivepose.nerf.render import composite_weights


def camera_box(camera_positions_local: np.ndarray, along_m: float, lateral_m: float, below_m: float,
               above_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Local box around the camera centres: +-along_m in x (the direction of travel), +-lateral_m in y, and from
    below_m under the lowest camera to above_m over it in z."""
    p = np.asarray(camera_positions_local, dtype=np.float64).reshape(-1, 3)
    lo = np.array([p[:, 0].min() - along_m, p[:, 1].min() - lateral_m, p[:, 2].min() - below_m])
    hi = np.array([p[:, 0].max() + along_m, p[:, 1].max() + lateral_m, p[:, 2].min() + above_m])
    return lo, hi


@dataclass
class ProposalSettings:
    rounds: Sequence[int] = (64, 32)
    samples: int = 24
    linear_until_m: float = 5.0
    uniform_mix: float = 0.1
    near_m: float = 0.3
    far_m: float = 60.0


class CameraOnlyModel(nn.Module):
    """Field + sky of one subsequence, supervised by camera rays only; `data` is rebuilt, not saved."""

    def __init__(self, data: SubsequenceData, bbox_min: Sequence[float], bbox_max: Sequence[float],
                 cell_sizes_m: Sequence[float], plane_channels: int, max_plane_resolution: int, hidden: int,
                 geo_features: int, appearance_dim: int, plane_combine: str, density_bias: float,
                 sampling: ProposalSettings, seed: int):
        super().__init__()
        self.data = data
        n_app = max(1, len(data.cameras))
        self.field = TriplaneField(bbox_min, bbox_max, cell_sizes_m, plane_channels, max_plane_resolution, hidden,
                                   geo_features, n_app, appearance_dim, plane_combine, density_bias, seed=seed)
        self.sky = SkyModel(n_app, appearance_dim)
        self.sampling = sampling

    def base_camera_poses(self) -> torch.Tensor:
        """(n_images, 4, 4) T_local_from_camera of every image with the initial rig and extrinsics."""
        d = self.data
        return d.image_T_local_from_rig @ d.T_rig_from_camera[d.image_sensor]

    def _density(self, x: torch.Tensor) -> torch.Tensor:
        return self.field(x)[0]

    def render(self, origins: torch.Tensor, dirs: torch.Tensor, sensor: torch.Tensor,
               generator: torch.Generator) -> dict[str, torch.Tensor]:
        """Colour of rays (local origins (N, 3), unit directions (N, 3), camera sensor index (N,)). Returns rgb
        (N, 3), expected depth (N,; inf for rays that miss the box), and, for the rays inside the box (`inside`
        (N,) bool), their weights (M, S) and interval edges (M, S + 1, in metres) and `spacing` (the same edges in
        `proposal.normalised_spacing`, for the distortion loss)."""
        s = self.sampling
        sky = self.sky(dirs.detach(), sensor)  # the sky does not move with the pose: no pose gradient
        with torch.no_grad():
            t_in, t_out = box_intersection(origins, dirs, self.field.bbox_min, self.field.bbox_max)
            near = t_in.clamp(min=s.near_m)
            far = t_out.clamp(max=s.far_m)
            inside = far > near + 1e-3
        rgb = sky
        depth = torch.full_like(t_in, math.inf)
        idx = inside.nonzero(as_tuple=True)[0]
        weights = edges = spacing = None
        if len(idx):
            o, d = origins[idx], dirs[idx]
            edges = proposal_edges(self._density, o.detach(), d.detach(), near[idx], far[idx], list(s.rounds),
                                   s.samples, s.linear_until_m, s.uniform_mix, generator)
            t, delta = midpoints(edges)
            x = o[:, None, :] + t[:, :, None] * d[:, None, :]
            app = sensor[idx][:, None].expand(-1, t.shape[1]).reshape(-1)
            sigma, colour = self.field(x.reshape(-1, 3), app)
            weights, left = composite_weights(sigma.view(len(idx), -1), delta)
            rgb_in = (weights[:, :, None] * colour.view(len(idx), -1, 3)).sum(1) + left[:, None] * sky[idx]
            rgb = rgb.index_put((idx,), rgb_in)
            depth = depth.index_put((idx,), expected_depth(weights, t, far[idx], left).to(depth.dtype))
            spacing = normalised_spacing(edges, s.linear_until_m)
        return {"rgb": rgb, "depth": depth, "inside": inside, "weights": weights, "edges": edges,
                "spacing": spacing}
