"""LPIPS, when it can run here: `load_lpips()` returns a callable, or a precise reason why not.

LPIPS (`pip install lpips`) needs torchvision and its backbone weights (AlexNet by default), which torchvision
downloads into `$TORCH_HOME/hub/checkpoints` (`torch.hub.get_dir()/checkpoints`) on first use; with no network
that download fails. The linear-layer weights ship inside the lpips wheel (`lpips/weights/v0.1/alex.pth`, checked
for lpips 0.1.4). This module only checks local facts (installed packages, files on disk) and never downloads
anything: while the model is built, `torch.hub`'s download function is replaced by one that raises.

`pnet_rand=True` builds a randomly initialised backbone (`lpips.LPIPS(pnet_rand=True)`: torchvision is asked for
no weights at all, checked with downloads blocked); its distances are not perceptual scores, only a check of
the plumbing (tests).
"""
from __future__ import annotations

import contextlib
import importlib.util
import os
import warnings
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


def unavailable_reason(net: str = "alex", pnet_rand: bool = False) -> str | None:
    """Why LPIPS cannot run here (None when everything it needs is present); a random backbone (`pnet_rand`)
    needs no backbone weights."""
    if net not in BACKBONE_FILES:
        return f"unknown LPIPS backbone {net!r}: use one of {sorted(BACKBONE_FILES)}"
    if _find_spec("torch") is None:
        return "torch not installed: pip install torch (the CPU wheel), then pip install lpips torchvision"
    if _find_spec("lpips") is None:
        return "lpips not installed: pip install lpips torchvision"
    if _find_spec("torchvision") is None:
        return "torchvision not installed (lpips needs it): pip install torchvision"
    weights = torch_checkpoints_dir() / BACKBONE_FILES[net]
    if not pnet_rand and not weights.is_file():
        return (f"backbone weights missing at {weights}: put {BACKBONE_FILES[net]} in $TORCH_HOME/hub/checkpoints "
                f"(it is not downloaded at run time)")
    return None


@contextlib.contextmanager
def _downloads_blocked():
    """torch.hub (which torchvision uses for weights) raises instead of downloading while this is active."""
    import torch.hub

    def refuse(url, *args, **kwargs):
        raise RuntimeError(f"drivepose does not download at run time (asked for {url})")

    saved = torch.hub.download_url_to_file
    torch.hub.download_url_to_file = refuse
    try:
        yield
    finally:
        torch.hub.download_url_to_file = saved


def load_lpips(net: str = "alex", device: str = "cpu", pnet_rand: bool = False, spatial: bool = False,
               seed: int = 0) -> LpipsFn | str:
    """A function `(image_a, image_b) -> LPIPS distance` for (H, W, 3) RGB images (uint8, or float in [0, 1]),
    or the reason string when LPIPS cannot run here. With `spatial`, the function returns the (H, W) distance
    map instead of its mean. `pnet_rand`: random backbone (seeded by `seed`), see the module docstring."""
    reason = unavailable_reason(net, pnet_rand)
    if reason is not None:
        return reason
    try:
        import lpips
        import torch

        with _downloads_blocked(), warnings.catch_warnings(), torch.random.fork_rng(devices=[]):
            warnings.simplefilter("ignore", UserWarning)  # torchvision's `pretrained=` deprecation notices
            torch.manual_seed(seed)
            model = lpips.LPIPS(net=net, pnet_rand=pnet_rand, spatial=spatial, verbose=False).to(device).eval()
    except Exception as e:  # noqa: BLE001 - a broken install: say what failed rather than crash the evaluation
        return f"lpips failed to load ({type(e).__name__}: {e})"

    def distance(image_a: np.ndarray, image_b: np.ndarray):
        def tensor(im: np.ndarray):
            x = np.asarray(im, dtype=np.float32)
            if np.asarray(im).dtype == np.uint8:
                x = x / 255.0
            return torch.from_numpy(x * 2.0 - 1.0).permute(2, 0, 1)[None].to(device)  # lpips wants [-1, 1]

        with torch.no_grad():
            out = model(tensor(image_a), tensor(image_b))
        return out[0, 0].cpu().numpy() if spatial else float(out.item())

    return distance


__all__ = ["load_lpips", "unavailable_reason", "torch_checkpoints_dir", "BACKBONE_FILES"]
