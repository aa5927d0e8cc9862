"""Resolve the `device` config value (`auto`, `cpu`, `cuda`, `cuda:1`)."""
from __future__ import annotations

import contextlib

import torch

from drivepose.errors import ConfigError


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device {name!r} was asked for but torch sees no CUDA device", "config: device",
                          "use device=cpu or device=auto, or install a CUDA build of torch")
    if name != "cpu" and not name.startswith("cuda"):
        raise ConfigError(f"unknown device {name!r}", "config: device", "use auto, cpu or cuda")
    return torch.device(name)


@contextlib.contextmanager
def deterministic(enabled: bool, device: torch.device):
    """torch's deterministic algorithms inside the block (restored after), so a run is repeatable for a seed."""
    previous = torch.are_deterministic_algorithms_enabled()
    previous_warn = torch.is_deterministic_algorithms_warn_only_enabled()
    if enabled:  # grid_sample's CUDA backward has no deterministic kernel: warn there instead of failing
        torch.use_deterministic_algorithms(True, warn_only=device.type == "cuda")
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(previous, warn_only=previous_warn)
