"""Losses: photometric, LiDAR expected depth, and line of sight (Urban Radiance Fields, Rematas et al. 2022).

The line-of-sight term makes density sit *on* the measured surface: the opacity accumulated before
`range - eps` must be ~0 (free space seen by the beam) and the opacity accumulated by `range + eps` must be ~1.
"""
from __future__ import annotations

import torch


def photometric_loss(rgb: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return ((rgb - target) ** 2).mean()


def expected_depth(weights: torch.Tensor, t: torch.Tensor, t_far: torch.Tensor,
                   transmittance_left: torch.Tensor) -> torch.Tensor:
    """Expected distance; the light that passes every sample counts as being at `t_far`."""
    return (weights * t).sum(-1) + transmittance_left * t_far


def depth_l1_loss(depth: torch.Tensor, ranges: torch.Tensor) -> torch.Tensor:
    return (depth - ranges).abs().mean()


def line_of_sight_loss(weights: torch.Tensor, t: torch.Tensor, ranges: torch.Tensor, eps: float) -> torch.Tensor:
    """(opacity before range - eps)^2 + (1 - opacity up to range + eps)^2, averaged over rays."""
    before = (weights * (t < (ranges[:, None] - eps))).sum(-1)
    upto = (weights * (t <= (ranges[:, None] + eps))).sum(-1)
    return (before ** 2 + (1.0 - upto) ** 2).mean()
