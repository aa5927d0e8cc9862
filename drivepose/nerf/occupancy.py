"""A LiDAR occupancy grid per subsequence and the ray march that finds where a camera ray meets the surface.

The grid is built from the scans accumulated with the *initial* poses; their errors (<= ~20-30 cm) are covered
by dilating the occupied voxels. Camera rays then get their samples in a short window around the first occupied
voxel instead of uniformly along 60 m (DESIGN.md section 7: uniform samples did not converge).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F


class OccupancyGrid:
    def __init__(self, points_local: np.ndarray, bbox_min: Sequence[float], bbox_max: Sequence[float],
                 voxel_size: float = 0.2, dilation: int = 1, device: torch.device | str = "cpu"):
        self.voxel_size = float(voxel_size)
        self.dilation = int(dilation)
        self.bbox_min = torch.tensor(list(bbox_min), dtype=torch.float32, device=device)
        self.bbox_max = torch.tensor(list(bbox_max), dtype=torch.float32, device=device)
        extent = np.asarray(bbox_max, dtype=np.float64) - np.asarray(bbox_min, dtype=np.float64)
        self.shape = tuple(int(s) for s in np.maximum(np.ceil(extent / voxel_size), 1).astype(int))
        idx = np.floor((np.asarray(points_local, dtype=np.float64) - np.asarray(bbox_min))
                       / voxel_size).astype(np.int64)
        keep = ((idx >= 0) & (idx < np.asarray(self.shape))).all(axis=1)
        idx = idx[keep]
        occ = torch.zeros(self.shape, dtype=torch.float32)
        occ[idx[:, 0], idx[:, 1], idx[:, 2]] = 1.0
        if dilation > 0:
            k = 2 * dilation + 1
            occ = F.max_pool3d(occ[None, None], kernel_size=k, stride=1, padding=dilation)[0, 0]
        self.occupied = occ.to(device=device, dtype=torch.bool)
        # grid_sample wants (1, 1, Z, Y, X) volumes; the coarse level is a 4x max-pool (empty-space skipping).
        self._volume = occ.permute(2, 1, 0)[None, None].contiguous().to(device)
        self._extent = torch.tensor(self.shape, dtype=torch.float32, device=device) * self.voxel_size
        pad = [(-s) % 4 for s in self.shape]
        padded = F.pad(occ, (0, pad[2], 0, pad[1], 0, pad[0]))
        coarse = F.max_pool3d(padded[None, None], kernel_size=4, stride=4)[0, 0]
        self._coarse_voxel = 4 * self.voxel_size
        self._coarse_volume = coarse.permute(2, 1, 0)[None, None].contiguous().to(device)
        self._coarse_extent = torch.tensor(coarse.shape, dtype=torch.float32, device=device) * self._coarse_voxel

    def rebuilt(self, points_local: np.ndarray) -> OccupancyGrid:
        """The same box, voxels and dilation over other points (e.g. the scans moved by a refined trajectory)."""
        return OccupancyGrid(points_local, self.bbox_min.cpu().numpy(), self.bbox_max.cpu().numpy(), self.voxel_size,
                             self.dilation, device=self.bbox_min.device)

    @property
    def fraction_occupied(self) -> float:
        return float(self.occupied.float().mean())

    def lookup(self, points: torch.Tensor) -> torch.Tensor:
        """(..., 3) local points -> (...,) bool occupied (False outside the grid)."""
        return self._lookup(points - self.bbox_min, self._volume, self._extent)

    @staticmethod
    def _lookup(points: torch.Tensor, volume: torch.Tensor, extent: torch.Tensor) -> torch.Tensor:
        """Points relative to the grid's corner -> occupied."""
        # grid_sample (nearest, zero padding) is one fused C++/CUDA kernel: ~3x faster than index arithmetic.
        shape = points.shape[:-1]
        u = points.reshape(1, 1, -1, 1, 3) / extent * 2.0 - 1.0
        v = F.grid_sample(volume, u, mode="nearest", padding_mode="zeros", align_corners=False)
        return v.reshape(shape) > 0.5

    @torch.no_grad()
    def first_hit(self, origins: torch.Tensor, directions: torch.Tensor, near: float, far: float,
                  step: float | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Distance along unit `directions` to the first occupied voxel in [near, far], to the end of that run
        of occupied voxels (the surface lies in between: at grazing angles the run is long), and a hit mask.

        Two levels: march a 4x coarser (max-pooled) grid at half its voxel size, then the fine grid from just
        before the coarse hit over a few coarse voxels. A coarse hit without a fine one (a ray grazing a coarse
        voxel) is resolved by a second fine march further on.
        """
        step = step or 0.5 * self.voxel_size
        o = origins - self.bbox_min
        # non-finite poses (a diverging run) must not crash the march: the loss guard reports them
        t_exit = torch.nan_to_num(self._exit_distance(o, directions), nan=0.0).clamp(max=far)
        coarse_step = 0.5 * self._coarse_voxel
        t_hit = torch.full_like(t_exit, far)
        t_end = torch.full_like(t_exit, far)
        hit = torch.zeros_like(t_exit, dtype=torch.bool)
        t_from = torch.full_like(t_exit, near)
        active = t_exit > t_from
        for _ in range(3):
            if not bool(active.any()):
                break
            idx = active.nonzero(as_tuple=True)[0]
            oi, di, t0, t1 = o[idx], directions[idx], t_from[idx], t_exit[idx]
            n_coarse = max(1, int(torch.ceil(((t1 - t0).max()) / coarse_step).item()) + 1)
            ts = t0[:, None] + coarse_step * torch.arange(n_coarse, device=o.device, dtype=o.dtype)[None, :]
            occ = self._lookup(oi[:, None, :] + ts[:, :, None] * di[:, None, :], self._coarse_volume,
                               self._coarse_extent) & (ts <= t1[:, None])
            found = occ.any(-1)
            tc = torch.gather(ts, 1, occ.to(torch.uint8).argmax(-1, keepdim=True))[:, 0]
            # fine march over [tc - one coarse voxel, tc + 3 coarse voxels]
            n_fine = int(round(4 * self._coarse_voxel / step)) + 1
            tf = (tc - self._coarse_voxel).clamp(min=t0)[:, None] + step * torch.arange(
                n_fine, device=o.device, dtype=o.dtype)[None, :]
            occ_f = self._lookup(oi[:, None, :] + tf[:, :, None] * di[:, None, :], self._volume, self._extent) \
                & (tf <= t1[:, None]) & found[:, None]
            fine_found = occ_f.any(-1)
            first = occ_f.to(torch.uint8).argmax(-1, keepdim=True)
            tfh = torch.gather(tf, 1, first)[:, 0]
            # end of the occupied run: the first free sample after the first occupied one (or the window's end)
            after = (torch.arange(n_fine, device=o.device)[None, :] > first) & ~occ_f
            last = torch.where(after.any(-1), after.to(torch.uint8).argmax(-1),
                               torch.full_like(first[:, 0], n_fine - 1))
            tfe = torch.gather(tf, 1, last[:, None])[:, 0]
            t_hit[idx] = torch.where(fine_found, tfh, t_hit[idx])
            t_end[idx] = torch.where(fine_found, tfe, t_end[idx])
            hit[idx] = fine_found
            # coarse hit but no fine hit: continue after the fine window
            again = found & ~fine_found
            active = torch.zeros_like(active)
            active[idx[again]] = True
            t_from[idx[again]] = tf[again, -1]
        return t_hit, t_end, hit

    def _exit_distance(self, o: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        """Distance along d from o (relative to bbox_min) to where the ray leaves the grid's box."""
        safe = torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
        t_upper = torch.where(safe > 0, (self._extent - o) / safe, -o / safe)
        return t_upper.min(-1).values.clamp(min=0.0)
