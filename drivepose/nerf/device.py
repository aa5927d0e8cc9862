"""Resolve the `device` config value (`auto`, `cpu`, `cuda`, `cuda:1`)."""
from __future__ import annotations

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
