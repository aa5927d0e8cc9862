"""What every rendering-based optimizer run (`moisst`, `soac`, `nerfacto`) does around its own work.

```python
run = MyRun(config, scene, init, subsequences, workdir, progress)   # has .device and .restore()
with run_session(run, config):          # seeded, peak memory reset, deterministic, checkpoint restored
    ...                                 # the method's stages
    record["peak_memory_mb"] = peak_memory_mb(run.device)
```
"""
from __future__ import annotations

import contextlib
import resource
import sys
from typing import Any, Iterator

import numpy as np
import torch

from drivepose.model import PoseSet, Subsequence

from .device import deterministic


def whole_scene_subsequence(init: PoseSet) -> Subsequence:
    """The whole init trajectory as one subsequence (id `all`), for a run given no subsequence."""
    t = init.trajectory
    return Subsequence("all", t.start_ns, t.end_ns, float(t.travelled_distance()[-1]), 0, len(t) - 1)


def peak_memory_mb(device: torch.device) -> float:
    """Peak memory of the run so far: CUDA allocations on a GPU (reset by `run_session`), else the process RSS."""
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / 1024.0 if sys.platform != "darwin" else rss / 2**20


@contextlib.contextmanager
def run_session(run: Any, config: Any) -> Iterator[None]:
    """Seed torch and numpy from `config.seed`, reset the CUDA peak-memory counter, enter `deterministic` mode
    (`config.deterministic`, restored on exit) and call `run.restore()` (resume from its checkpoint, if any)."""
    torch.manual_seed(config.seed)
    np.random.seed(config.seed % 2**32)
    if run.device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(run.device)
    with deterministic(config.deterministic, run.device):
        run.restore()
        yield


__all__ = ["run_session", "peak_memory_mb", "whole_scene_subsequence"]
