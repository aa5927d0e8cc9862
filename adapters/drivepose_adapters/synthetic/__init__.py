"""Synthetic street scenes with exact ground truth: the embedded default dataset of drivepose.

`SyntheticAdapter(Config(preset="tiny")).convert(None, None, out, progress)` writes a scene (format v1) with
pose sets `ground_truth` and `original` (ground truth perturbed by a recorded amount). See docs/synthetic.md.
"""
from .adapter import SyntheticAdapter, build
from .config import PRESETS, Config

__all__ = ["SyntheticAdapter", "Config", "PRESETS", "build"]
