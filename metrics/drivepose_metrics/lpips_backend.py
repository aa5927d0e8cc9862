"""LPIPS, when it can run here: `load_lpips()` returns a callable, or a precise reason why not.

LPIPS (`pip install lpips`) needs torchvision, which the CPU torch install of drivepose does not bring, and its
backbone weights (AlexNet by default), which torchvision downloads into `$TORCH_HOME/hub/checkpoints` on first use;
with no network that download fails. The linear-layer weights ship inside the lpips package. This module only
checks local facts (installed packages, files on disk) and never downloads anything.
"""
from __future__ import annotations

import importlib.util
import os
from pathlib import Path
from typing import Callable

import numpy as np

# torchvision's file names of the ImageNet backbones lpips uses (torchvision.models.*_Weights.IMAGENET1K_V1)
BACKBONE_FILES = {"alex": "alexnet-owt-7be5be79.pth", "vgg": "vgg16-397923af.pth",
                  "squeeze": "squeezenet1_1-b8a52dc0.pth"}

LpipsFn = Callable[[np.ndarray, np.ndarray], float]


def _find_spec(name: str):
    return importlib.util.find_spec(name)


def torch_checkpoints_dir() -> Path:
    """Where torchvision looks for (and would download) backbone weights: `torch.hub.get_dir()/checkpoints`."""
    try:
        import torch.hub

        return Path(torch.hub.get_dir()) / "checkpoints"
    except ImportError:  # torch.hub's default, without torch
        cache = os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache"))
        return Path(os.environ.get("TORCH_HOME", os.path.join(cache, "torch"))) / "hub" / "checkpoints"


def unavailable_reason(net: str = "alex") -> str | None:
    """Why LPIPS cannot run here (None when everything it needs is present)."""
    if net not in BACKBONE_FILES:
        return f"unknown LPIPS backbone {net!r}: use one of {sorted(BACKBONE_FILES)}"
    if _find_spec("torch") is None:
        return "torch not installed: pip install torch (the CPU wheel), then pip install lpips torchvision"
    if _find_spec("lpips") is None:
        return "lpips not installed: pip install lpips torchvision"
    if _find_spec("torchvision") is None:
        return "torchvision not installed (lpips needs it): pip install torchvision"
    weights = torch_checkpoints_dir() / BACKBONE_FILES[net]
    if not weights.is_file():
        return (f"backbone weights missing at {weights}: put {BACKBONE_FILES[net]} in $TORCH_HOME/hub/checkpoints "
                f"(it is not downloaded at run time)")
    return None


def load_lpips(net: str = "alex", device: str = "cpu") -> LpipsFn | str:
    """A function `(image_a, image_b) -> LPIPS distance` for (H, W, 3) RGB images (uint8, or float in [0, 1]),
    or the reason string when LPIPS cannot run here."""
    reason = unavailable_reason(net)
    if reason is not None:
        return reason
    try:
        import lpips
        import torch

        model = lpips.LPIPS(net=net, verbose=False).to(device).eval()
    except Exception as e:  # a broken install: say what failed rather than crash the evaluation
        return f"lpips failed to load ({type(e).__name__}: {e})"

    def distance(image_a: np.ndarray, image_b: np.ndarray) -> float:
        def tensor(im: np.ndarray):
            x = np.asarray(im, dtype=np.float32)
            if np.asarray(im).dtype == np.uint8:
                x = x / 255.0
            return torch.from_numpy(x * 2.0 - 1.0).permute(2, 0, 1)[None].to(device)  # lpips wants [-1, 1]

        with torch.no_grad():
            return float(model(tensor(image_a), tensor(image_b)).item())

    return distance


__all__ = ["load_lpips", "unavailable_reason", "torch_checkpoints_dir", "BACKBONE_FILES"]
