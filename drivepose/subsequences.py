"""Subsequences: pieces of a drive cut by travelled distance, as the seed paper builds them.

Herau et al. optimise and score poses on short pieces of each drive: KITTI-360 in 50 m pieces starting at frame
500, nuScenes on the first 30 m of each scene, Waymo on the first 50 m. `PRESETS` holds these settings;
`split_by_distance(trajectory, **PRESETS["kitti360"])` applies one.

Pieces are made of samples of the trajectory you pass: pass one sampled at the reference sensor's frames
(`frames_trajectory(pose_set, timestamps_ns)`) so `first_index` / `last_index` are frame indices, as the paper's
"from frame 500" is. Consecutive pieces share their boundary sample when `overlap_m` is 0, so every metre of the
drive after `first_index` belongs to a piece; `Subsequence.contains` is inclusive at both ends.
"""
from __future__ import annotations

import difflib
import math
from typing import Any

import numpy as np

from .errors import DriveposeError
from .model import PoseSet, Subsequence, Trajectory

PRESETS: dict[str, dict[str, Any]] = {
    # 50 m pieces from frame 500 (the first frames of each KITTI-360 drive are often stationary or badly posed).
    "kitti360": dict(length_m=50.0, first_index=500),
    # the first 30 m of each ~20 s scene
    "nuscenes": dict(length_m=30.0, max_count=1),
    # the first 50 m of each ~20 s segment
    "waymo": dict(length_m=50.0, max_count=1),
    # PandaSet sequences are ~8 s long (80 frames at 10 Hz), often shorter than 50 m and not in the paper: use the
    # whole sequence, capped at its first 50 m; a sequence shorter than 50 m is kept whole (min_length_m=0).
    "pandaset": dict(length_m=50.0, max_count=1, min_length_m=0.0),
}


def split_by_distance(
    trajectory: Trajectory,
    length_m: float,
    first_index: int = 0,
    overlap_m: float = 0.0,
    max_count: int | None = None,
    min_length_m: float | None = None,
    id_format: str = "{:03d}",
) -> list[Subsequence]:
    """Cut `trajectory` into pieces of `length_m` metres of travelled path, starting at sample `first_index`.

    Each piece runs from its first sample to the first sample at least `length_m` further along the path (so it is
    `length_m` or a little more; `Subsequence.length_m` is the actual length). The next piece starts at the last
    sample at least `overlap_m` before the previous end (the end sample itself when `overlap_m` is 0). At most
    `max_count` pieces are made. The last, partial piece is kept only if it is at least `min_length_m` long
    (default `length_m`, i.e. dropped). Ids are `id_format.format(k)` for k = 0, 1, ...
    """
    if not (math.isfinite(length_m) and length_m > 0):
        raise DriveposeError(f"length_m must be a positive number of metres, got {length_m!r}", "subsequences")
    if not (math.isfinite(overlap_m) and 0.0 <= overlap_m < length_m):
        raise DriveposeError(f"overlap_m must be in [0, length_m={length_m}), got {overlap_m!r}", "subsequences")
    if max_count is not None and max_count < 1:
        raise DriveposeError(f"max_count must be at least 1 or None, got {max_count!r}", "subsequences")
    min_len = length_m if min_length_m is None else float(min_length_m)
    if not (math.isfinite(min_len) and min_len >= 0):
        raise DriveposeError(f"min_length_m must be a non-negative number, got {min_length_m!r}", "subsequences")
    n = len(trajectory)
    if not 0 <= int(first_index) < n:
        raise DriveposeError(f"first_index {first_index} is outside the trajectory's {n} samples",
                             f"subsequences of {trajectory.where}", "use a smaller first_index (e.g. 0)")
    d = trajectory.travelled_distance()  # non-decreasing
    t = trajectory.timestamps_ns
    tol = 1e-9 * max(1.0, length_m)
    pieces: list[Subsequence] = []
    s = int(first_index)
    while s < n - 1 and (max_count is None or len(pieces) < max_count):
        e = int(np.searchsorted(d, d[s] + length_m - tol, side="left"))
        partial = e >= n
        e = min(max(e, s + 1), n - 1)
        length = float(d[e] - d[s])
        if partial and length < min_len - tol:
            break
        pieces.append(Subsequence(id_format.format(len(pieces)), int(t[s]), int(t[e]), length, s, e))
        if partial:
            break
        if overlap_m > 0:
            s = max(int(np.searchsorted(d, d[e] - overlap_m + tol, side="right")) - 1, s + 1)
        else:
            s = e
    return pieces


def split_preset(trajectory: Trajectory, dataset: str, **overrides: Any) -> list[Subsequence]:
    """`split_by_distance` with the paper's settings for `dataset` (a key of `PRESETS`), optionally overridden."""
    if dataset not in PRESETS:
        close = difflib.get_close_matches(dataset, PRESETS, n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise DriveposeError(f"no subsequence preset {dataset!r}", "subsequences",
                             f"{hint}use one of {sorted(PRESETS)} or call split_by_distance directly")
    return split_by_distance(trajectory, **{**PRESETS[dataset], **overrides})


def frames_trajectory(pose_set: PoseSet, timestamps_ns: np.ndarray, sensor: str | None = None,
                      outside: str = "raise") -> Trajectory:
    """`T_world_from_sensor` of `sensor` (default: the reference sensor) at its frame times, for splitting."""
    sensor = sensor or pose_set.reference_sensor
    t = np.asarray(timestamps_ns, dtype=np.int64)
    return Trajectory(t, pose_set.T_world_from_sensor(sensor, t, outside), where=f"pose set {pose_set.name}: {sensor}")
