"""Proposal-style sampling for camera rays without LiDAR: where along a ray to put the samples that carry gradients.

The two-stage optimizers put camera samples around the first occupied voxel of a LiDAR occupancy grid
(`occupancy.py`). A method without LiDAR (the Nerfacto-style baseline) must find the surface from the field
itself, the way nerfstudio's nerfacto does with its proposal sampler (Barron et al., mip-NeRF 360; nerfstudio
`ProposalNetworkSampler` with `UniformLinDispPiecewiseSampler` for the first round and `PDFSampler` afterwards).
In spirit, not in code:

1. `lindisp_edges`: bin edges spaced uniformly in a *contracted* distance s(t) = t / L for t < L and
   2 - L / t beyond (linear near the camera, uniform in disparity far away, like nerfstudio's piecewise sampler
   with its unit distance replaced by `linear_until_m`), jittered per bin.
2. A cheap density pass of the scene field at the bin midpoints, without gradient (nerfstudio trains small
   proposal fields for this; here the scene field is the proposal: one network to fit, no interlevel loss).
3. `resample_edges`: new edges drawn by inverse-CDF from the piecewise-constant PDF of the compositing weights
   (padded with a uniform share so free space keeps being explored), repeated for each proposal round.

The returned samples are interval midpoints with their widths, ready for `render.composite_weights`. The
distances carry no gradient (as in NeRF); pose gradients flow through the ray origins and directions.
`distortion_loss` is mip-NeRF 360's regulariser on those intervals in `normalised_spacing` (nerfacto weights it
0.002): it concentrates
each ray's weight on one compact surface, which a camera-only field needs to avoid floaters.
"""
from __future__ import annotations

from typing import Callable, Sequence

import torch

from .render import composite_weights


def contract_distance(t: torch.Tensor, linear_until_m: float) -> torch.Tensor:
    """s(t): t / L below L, 2 - L / t above (in [0, 2))."""
    x = t / linear_until_m
    return torch.where(x < 1.0, x, 2.0 - 1.0 / x.clamp(min=1e-9))


def uncontract_distance(s: torch.Tensor, linear_until_m: float) -> torch.Tensor:
    """Inverse of `contract_distance`."""
    return linear_until_m * torch.where(s < 1.0, s, 1.0 / (2.0 - s).clamp(min=1e-9))


def lindisp_edges(near: torch.Tensor, far: torch.Tensor, n: int, linear_until_m: float,
                  generator: torch.Generator | None = None, jitter: bool = True) -> torch.Tensor:
    """(N, n + 1) sorted bin edges from near to far (each (N,)), uniform in the contracted distance; with `jitter`
    the inner edges move randomly inside their bins (stratified sampling), the ends stay at near and far."""
    s0 = contract_distance(near, linear_until_m)
    s1 = contract_distance(far, linear_until_m)
    k = torch.arange(n + 1, device=near.device, dtype=near.dtype)
    if jitter:
        u = torch.rand(near.shape[0], n + 1, device=near.device, dtype=near.dtype, generator=generator)
        u[:, 0], u[:, -1] = 0.5, 0.5  # the ends stay at near and far
        k = (k[None, :] + u - 0.5).clamp(0.0, float(n))
    else:
        k = k[None, :].expand(near.shape[0], -1)
    s = s0[:, None] + (s1 - s0)[:, None] * k / n
    return uncontract_distance(s, linear_until_m).clamp(min=near[:, None], max=far[:, None])


def resample_edges(edges: torch.Tensor, weights: torch.Tensor, n: int, uniform_mix: float = 0.1,
                   generator: torch.Generator | None = None, jitter: bool = True) -> torch.Tensor:
    """(N, n + 1) sorted edges drawn by inverse CDF from the piecewise-constant PDF that puts `weights` (N, B)
    on the bins `edges` (N, B + 1). A share `uniform_mix` of the probability is spread over the bins in
    proportion to their width, so empty space (and a field that is still uniform) keeps getting samples."""
    N, B = weights.shape
    w = weights.clamp(min=0.0)
    width = (edges[:, 1:] - edges[:, :-1]).clamp(min=0.0)
    w_sum = w.sum(-1, keepdim=True)
    width_sum = width.sum(-1, keepdim=True).clamp(min=1e-9)
    pdf = torch.where(w_sum > 1e-9, w / w_sum.clamp(min=1e-9), width / width_sum)
    pdf = (1.0 - uniform_mix) * pdf + uniform_mix * width / width_sum
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, -1)], dim=-1)
    cdf = cdf / cdf[:, -1:].clamp(min=1e-9)
    if jitter:  # stratified: one uniform draw per output bin, the ends pinned to 0 and 1
        u = (torch.arange(n + 1, device=edges.device, dtype=edges.dtype)[None, :]
             + torch.rand(N, n + 1, device=edges.device, dtype=edges.dtype, generator=generator) - 0.5) / n
        u[:, 0], u[:, -1] = 0.0, 1.0
        u = u.clamp(0.0, 1.0)
    else:
        u = torch.linspace(0.0, 1.0, n + 1, device=edges.device, dtype=edges.dtype)[None, :].expand(N, -1)
    u = u.contiguous()
    idx = torch.searchsorted(cdf.contiguous(), u, right=True).clamp(1, B) - 1
    c0, c1 = torch.gather(cdf, 1, idx), torch.gather(cdf, 1, idx + 1)
    e0, e1 = torch.gather(edges, 1, idx), torch.gather(edges, 1, idx + 1)
    frac = ((u - c0) / (c1 - c0).clamp(min=1e-9)).clamp(0.0, 1.0)
    out = e0 + frac * (e1 - e0)
    return torch.sort(out, dim=-1).values  # monotone up to rounding; sorting makes the widths non-negative


def midpoints(edges: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Interval midpoints (N, n) and widths (N, n) of edges (N, n + 1)."""
    return 0.5 * (edges[:, 1:] + edges[:, :-1]), (edges[:, 1:] - edges[:, :-1]).clamp(min=1e-6)


@torch.no_grad()
def proposal_edges(density: Callable[[torch.Tensor], torch.Tensor], origins: torch.Tensor, dirs: torch.Tensor,
                   near: torch.Tensor, far: torch.Tensor, rounds: Sequence[int], n_final: int,
                   linear_until_m: float = 5.0, uniform_mix: float = 0.1,
                   generator: torch.Generator | None = None) -> torch.Tensor:
    """(N, n_final + 1) bin edges concentrated where the field's density puts the ray's weight.

    `density` maps (M, 3) points to (M,) densities (the scene field without colour). `rounds` lists the number of
    samples of each proposal round: the first is spaced in contracted distance between near and far, the next
    ones are resampled from the previous round's weights; the final `n_final` samples come from the last round.
    """
    N = origins.shape[0]
    edges = lindisp_edges(near, far, rounds[0], linear_until_m, generator)
    for n_next in [*rounds[1:], n_final]:
        t, delta = midpoints(edges)
        x = origins[:, None, :] + t[:, :, None] * dirs[:, None, :]
        sigma = density(x.reshape(-1, 3)).view(N, -1)
        w, _ = composite_weights(sigma, delta)
        edges = resample_edges(edges, w, n_next, uniform_mix, generator)
    return edges


def normalised_spacing(edges: torch.Tensor, linear_until_m: float) -> torch.Tensor:
    """Edges (N, n + 1) in metres -> their contracted distance rescaled to [0, 1] per ray (first edge 0, last 1):
    the "spacing" coordinate in which nerfstudio evaluates the distortion loss, so its weight does not depend on
    the scene's size in metres."""
    s = contract_distance(edges, linear_until_m)
    return (s - s[:, :1]) / (s[:, -1:] - s[:, :1]).clamp(min=1e-9)


def distortion_loss(weights: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """mip-NeRF 360's distortion loss on intervals `edges` (N, n + 1) with weights (N, n), averaged over rays:
    sum_ij w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 (t_{i+1} - t_i), in the units of `edges` (pass
    `normalised_spacing(edges)`, as nerfstudio does: in metres the term would dwarf the photometric loss)."""
    m = 0.5 * (edges[:, 1:] + edges[:, :-1])
    width = edges[:, 1:] - edges[:, :-1]
    # pairwise term in O(n) with prefix sums: sum_i w_i (m_i * W_<i - S_<i), times 2
    w_cum = torch.cumsum(weights, -1)
    wm_cum = torch.cumsum(weights * m, -1)
    w_before = w_cum - weights
    wm_before = wm_cum - weights * m
    pair = 2.0 * (weights * (m * w_before - wm_before)).sum(-1)
    own = (weights ** 2 * width).sum(-1) / 3.0
    return (pair + own).mean()


def box_intersection(origins: torch.Tensor, dirs: torch.Tensor, bbox_min: torch.Tensor, bbox_max: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """Entry and exit distances (N,) of rays in an axis-aligned box (slab method); exit < entry: a miss."""
    safe = torch.where(dirs.abs() < 1e-9, torch.full_like(dirs, 1e-9), dirs)
    t0 = (bbox_min - origins) / safe
    t1 = (bbox_max - origins) / safe
    t_enter = torch.minimum(t0, t1).amax(-1)
    t_exit = torch.maximum(t0, t1).amin(-1)
    return t_enter, t_exit
