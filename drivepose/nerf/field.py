"""The scene field: multi-resolution tri-planes sampled with `grid_sample`, a tiny MLP decoder, and a sky model.

Why tri-planes: on this project's 2-core CPUs, `grid_sample` on dense planes/grids ran 10-25x faster than a
pure-torch hash grid for the same points (DESIGN.md section 7), and the same code runs unchanged on CUDA.
Each level has three axis-aligned planes (xy, xz, yz) of the subsequence's local box; a point's feature at a level
is the product (K-Planes) or the sum (EG3D) of its three bilinear plane samples. Levels are concatenated after
being scaled by coarse-to-fine weights (`set_level_weights`), so fine levels can be switched on progressively.
Density comes from a truncated exponential (sharp surfaces need densities of ~100/m), colour from a sigmoid,
with a per-camera appearance (exposure / white balance differ per camera, not per image): either an embedding fed to
the colour decoder (`appearance="embedding"`, as in NeRF-W / nerfacto) or a per-camera affine colour correction of
the decoded colour (`appearance="affine"`: gain and bias per channel). The embedding can learn a different colour
field per camera, which hides exactly the cross-camera disagreement that calibrates the cameras; the affine model
can only change exposure and white balance.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from .encoding import fourier_features

_PLANES = ((0, 1), (0, 2), (1, 2))  # xy, xz, yz


class _TruncExp(torch.autograd.Function):
    """exp(min(x, 15)) with its gradient computed at min(x, 15): exploding densities / density gradients are what
    diverges first (an infinite density makes the compositing weights inf - inf = NaN); e^15 / m is opaque
    within microns, far beyond what any sample spacing resolves."""

    @staticmethod
    def forward(ctx, x):
        ctx.save_for_backward(x)
        return torch.exp(x.clamp(max=15.0))

    @staticmethod
    def backward(ctx, g):
        (x,) = ctx.saved_tensors
        return g * torch.exp(x.clamp(max=15.0))


def trunc_exp(x: torch.Tensor) -> torch.Tensor:
    return _TruncExp.apply(x)


class AffineAppearance(nn.Module):
    """Per camera, colour' = colour * (1 + gain) + bias, per channel; `weight` (n, 6) = (gain, bias),
    zero = identity."""

    def __init__(self, n_appearance: int):
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(n_appearance, 6))

    def forward(self, index: torch.Tensor) -> torch.Tensor:
        return self.weight[index]


def plane_resolutions(extent: Sequence[float], cell_sizes: Sequence[float], max_resolution: int) -> list[list[int]]:
    """Per level, the number of samples along x, y, z (cell size capped by `max_resolution`)."""
    return [[int(min(max_resolution, max(2, math.ceil(e / c) + 1))) for e in extent] for c in cell_sizes]


class TriplaneField(nn.Module):
    """Density and colour in a subsequence's local box `[bbox_min, bbox_max]` (metres)."""

    def __init__(self, bbox_min: Sequence[float], bbox_max: Sequence[float], cell_sizes: Sequence[float],
                 channels: int = 8, max_resolution: int = 1024, hidden: int = 64, geo_features: int = 15,
                 n_appearance: int = 1, appearance_dim: int = 8, combine: str = "product",
                 density_bias: float = -1.0, seed: int = 0, appearance: str = "embedding"):
        super().__init__()
        if appearance not in ("embedding", "affine"):
            raise ValueError(f"appearance must be 'embedding' or 'affine', got {appearance!r}")
        self.appearance_mode = appearance
        if combine not in ("product", "sum"):
            raise ValueError(f"combine must be 'product' or 'sum', got {combine!r}")
        self.combine = combine
        self.register_buffer("bbox_min", torch.tensor(list(bbox_min), dtype=torch.float32))
        self.register_buffer("bbox_max", torch.tensor(list(bbox_max), dtype=torch.float32))
        extent = [float(b - a) for a, b in zip(bbox_min, bbox_max)]
        self.resolutions = plane_resolutions(extent, cell_sizes, max_resolution)
        self.n_levels = len(cell_sizes)
        self.channels = channels
        g = torch.Generator().manual_seed(seed)
        planes = []
        for res in self.resolutions:
            for a, b in _PLANES:
                # grid_sample reads (x, y) = (width, height): plane (a, b) is stored as (1, C, res_b, res_a).
                if combine == "product":  # products of ~1 keep every plane's gradient alive at the start
                    init = 1.0 + 0.1 * torch.randn(1, channels, res[b], res[a], generator=g)
                else:
                    init = 0.1 * torch.randn(1, channels, res[b], res[a], generator=g)
                planes.append(nn.Parameter(init))
        self.planes = nn.ParameterList(planes)
        self.register_buffer("level_weights", torch.ones(self.n_levels))
        self.density_bias = density_bias
        self.geo_features = geo_features
        self.geometry_mlp = nn.Sequential(nn.Linear(channels * self.n_levels, hidden), nn.ReLU(),
                                          nn.Linear(hidden, 1 + geo_features))
        if appearance == "affine":
            self.appearance = AffineAppearance(n_appearance)
            decoder_in = geo_features
        else:
            self.appearance = nn.Embedding(n_appearance, appearance_dim)
            nn.init.zeros_(self.appearance.weight)  # start with one shared appearance
            decoder_in = geo_features + appearance_dim
        self.colour_mlp = nn.Sequential(nn.Linear(decoder_in, hidden), nn.ReLU(), nn.Linear(hidden, 3))

    def set_level_weights(self, weights: Sequence[float]) -> None:
        self.level_weights.copy_(torch.as_tensor(list(weights), dtype=torch.float32))

    def grid_parameters(self) -> list[nn.Parameter]:
        return list(self.planes)

    def mlp_parameters(self) -> list[nn.Parameter]:
        return [*self.geometry_mlp.parameters(), *self.colour_mlp.parameters(), *self.appearance.parameters()]

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.bbox_min) / (self.bbox_max - self.bbox_min) * 2.0 - 1.0

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3) local points -> (N, channels * levels) plane features, levels scaled by their weights."""
        u = self.normalise(x)
        n = u.shape[0]
        feats = []
        for level in range(self.n_levels):
            f = None
            for k, (a, b) in enumerate(_PLANES):
                grid = u[:, (a, b)].view(1, n, 1, 2)
                s = F.grid_sample(self.planes[3 * level + k], grid, mode="bilinear", padding_mode="border",
                                  align_corners=True).view(self.channels, n)
                f = s if f is None else (f * s if self.combine == "product" else f + s)
            if self.combine == "product":
                # planes start at ~1 (so each gets a gradient); centring the product keeps a level that the
                # coarse-to-fine schedule switches on from shifting the decoder's input by a constant ~1.
                f = f - 1.0
            feats.append(f * self.level_weights[level])
        return torch.cat(feats, dim=0).t()

    def forward(self, x: torch.Tensor, appearance_index: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Density (N,) and colour (N, 3) at local points x (N, 3); colour is None without `appearance_index`."""
        h = self.geometry_mlp(self.features(x))
        sigma = trunc_exp(h[:, 0] + self.density_bias)
        inside = ((x >= self.bbox_min) & (x <= self.bbox_max)).all(-1)
        sigma = torch.where(inside, sigma, torch.zeros_like(sigma))  # nothing outside the box: it is sky
        if appearance_index is None:
            return sigma, None
        if self.appearance_mode == "affine":
            w = self.appearance(appearance_index)
            rgb = torch.sigmoid(self.colour_mlp(h[:, 1:])) * (1.0 + w[:, :3]) + w[:, 3:]
        else:
            rgb = torch.sigmoid(self.colour_mlp(torch.cat([h[:, 1:], self.appearance(appearance_index)], dim=-1)))
        return sigma, rgb


class SkyModel(nn.Module):
    """Colour of what lies beyond the field (sky, far background) as a function of the ray direction."""

    def __init__(self, n_appearance: int = 1, appearance_dim: int = 8, n_frequencies: int = 3, hidden: int = 32):
        super().__init__()
        self.n_frequencies = n_frequencies
        self.appearance = nn.Embedding(n_appearance, appearance_dim)
        nn.init.zeros_(self.appearance.weight)
        self.mlp = nn.Sequential(nn.Linear(3 * (1 + 2 * n_frequencies) + appearance_dim, hidden), nn.ReLU(),
                                 nn.Linear(hidden, 3))

    def forward(self, directions: torch.Tensor, appearance_index: torch.Tensor) -> torch.Tensor:
        enc = fourier_features(directions, self.n_frequencies)
        return torch.sigmoid(self.mlp(torch.cat([enc, self.appearance(appearance_index)], dim=-1)))
