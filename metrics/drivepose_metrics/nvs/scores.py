"""Per-image PSNR, SSIM and LPIPS of a rendered image against the real one, over its static pixels only.

Dynamic-object pixels (mask False) never count. SSIM and LPIPS look at neighbourhoods, so before they run the
rendered image gets the real pixels pasted into its masked region: both inputs are then identical there and a
moving car contributes no difference to the windows around it; their per-pixel maps are averaged over the static
pixels only.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

SSIM_SIGMA = 1.5  # Wang et al. 2004 / the NeRF literature: 11x11 Gaussian window, sigma 1.5
SSIM_WINDOW_PAD = 5  # (win_size - 1) // 2 for that window: scikit-image ignores this border in its mean


def _float(image: np.ndarray) -> np.ndarray:
    x = np.asarray(image)
    return x.astype(np.float64) / 255.0 if x.dtype == np.uint8 else x.astype(np.float64)


def psnr(rendered: np.ndarray, real: np.ndarray, static: np.ndarray) -> float:
    """dB over the static pixels (colours in [0, 1]); inf for identical images is capped at 100 dB."""
    diff = (_float(rendered) - _float(real))[static]
    mse = float(np.mean(diff ** 2)) if diff.size else float("nan")
    return float(-10.0 * np.log10(max(mse, 1e-10)))


def pasted(rendered: np.ndarray, real: np.ndarray, static: np.ndarray) -> np.ndarray:
    """The rendered image with the real pixels where the mask excludes (dynamic objects)."""
    return np.where(static[..., None], rendered, real)


def ssim(rendered: np.ndarray, real: np.ndarray, static: np.ndarray) -> float:
    """scikit-image SSIM map (Gaussian window, sigma 1.5, data range 1) averaged over the static pixels away from
    the image border (equal to `structural_similarity`'s own mean when nothing is masked)."""
    from skimage.metrics import structural_similarity

    a, b = _float(pasted(rendered, real, static)), _float(real)
    _, smap = structural_similarity(a, b, channel_axis=-1, data_range=1.0, gaussian_weights=True, sigma=SSIM_SIGMA,
                                    use_sample_covariance=False, full=True)
    smap = smap.mean(axis=-1)
    keep = np.zeros_like(static)
    p = SSIM_WINDOW_PAD
    keep[p:-p, p:-p] = static[p:-p, p:-p]
    return float(smap[keep].mean()) if keep.any() else float("nan")


def lpips_scorer(fn_spatial: Callable) -> Callable[[np.ndarray, np.ndarray, np.ndarray], float]:
    """Wrap a spatial LPIPS callable `(a, b) -> (h, w) map` into a masked per-image score."""

    def score(rendered: np.ndarray, real: np.ndarray, static: np.ndarray) -> float:
        dmap = np.asarray(fn_spatial(pasted(rendered, real, static), real))
        return float(dmap[static].mean()) if static.any() else float("nan")

    return score


__all__ = ["psnr", "ssim", "lpips_scorer", "pasted"]
