"""Configuration of the `moisst` optimizer: the shared neural-field configuration with MOISST's defaults.

No `from __future__ import annotations`: the CLI's `--set` coercion reads the real types.
"""
from dataclasses import dataclass

from drivepose.nerf.config import NerfConfig, as_dict, validate  # noqa: F401  (re-exported for the plugin)


@dataclass
class Config(NerfConfig):
    """MOISST: neural-rendering refinement of extrinsics (stage 1) and trajectory (stage 2)."""
