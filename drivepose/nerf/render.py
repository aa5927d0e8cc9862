"""Sample placement along rays and volume compositing (emission-absorption, as NeRF)."""
from __future__ import annotations

import torch


def stratified_samples(t_start: torch.Tensor, t_end: torch.Tensor, n: int,
                       generator: torch.Generator | None = None, jitter: bool = True
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """n stratified distances per ray in [t_start, t_end] (each (N,)), and each sample's bin width (N, n).

    With `jitter`, one uniform sample per bin (the unbiased estimator NeRF uses); without, bin centres.
    """
    width = (t_end - t_start).clamp(min=1e-4) / n
    k = torch.arange(n, device=t_start.device, dtype=t_start.dtype)
    if jitter:
        u = torch.rand(t_start.shape[0], n, device=t_start.device, dtype=t_start.dtype, generator=generator)
    else:
        u = torch.full((t_start.shape[0], n), 0.5, device=t_start.device, dtype=t_start.dtype)
    t = t_start[:, None] + (k + u) * width[:, None]
    return t, width[:, None].expand(-1, n)


def composite_weights(sigma: torch.Tensor, delta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample weights T_i (1 - exp(-sigma_i delta_i)) (N, S) and the transmittance left after them (N,)."""
    sd = sigma * delta
    # Exclusive cumulative sum built by shifting, not as cumsum - sd: with densities of 1e6+ the subtraction
    # cancels catastrophically in float32 and can give a transmittance above 1.
    csum_excl = torch.cumsum(torch.cat([torch.zeros_like(sd[:, :1]), sd[:, :-1]], dim=-1), dim=-1)
    transmittance = torch.exp(-csum_excl)  # light reaching sample i
    weights = transmittance * (1.0 - torch.exp(-sd))
    return weights, torch.exp(-(csum_excl[:, -1] + sd[:, -1]))
