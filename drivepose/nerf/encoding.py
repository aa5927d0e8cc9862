"""Fourier features and BARF-style coarse-to-fine weights.

BARF (Lin et al. 2021) switches on finer frequency bands / grid levels progressively so that early pose gradients
come from smooth, wide-basin signals; `coarse_to_fine_weights` is its raised-cosine window.
"""
from __future__ import annotations

import math

import torch


def coarse_to_fine_weights(progress: float, n_levels: int, start: float, end: float,
                           always_on: int = 1) -> list[float]:
    """Weight in [0, 1] of each level at training `progress` in [0, 1].

    The first `always_on` levels have weight 1; the others ramp in one after another (raised cosine) while
    `progress` goes from `start` to `end`; after `end` every level has weight 1.
    """
    ramped = n_levels - always_on
    if ramped <= 0 or progress >= end:
        return [1.0] * n_levels
    alpha = max(0.0, (progress - start) / max(end - start, 1e-9)) * ramped  # how many ramped levels are on
    weights = [1.0] * always_on
    for k in range(ramped):
        x = min(max(alpha - k, 0.0), 1.0)
        weights.append(0.5 * (1.0 - math.cos(math.pi * x)))
    return weights


def fourier_features(x: torch.Tensor, n_frequencies: int, weights: torch.Tensor | None = None) -> torch.Tensor:
    """(N, D) -> (N, D * (1 + 2 n_frequencies)): x, then sin/cos(2^k pi x) for k < n_frequencies.

    `weights` (n_frequencies,) scales each band (coarse-to-fine annealing); None = all ones.
    """
    if n_frequencies == 0:
        return x
    freqs = math.pi * 2.0 ** torch.arange(n_frequencies, dtype=x.dtype, device=x.device)
    angles = x[..., :, None] * freqs  # (N, D, F)
    w = torch.ones_like(freqs) if weights is None else weights.to(x)
    enc = torch.cat([torch.sin(angles) * w, torch.cos(angles) * w], dim=-1)  # (N, D, 2F)
    return torch.cat([x, enc.flatten(-2)], dim=-1)
