"""The time of each `vehicle_pose` after its frame key, estimated from the camera images' own vehicle poses.

vehicle_pose holds one world_from_vehicle per frame, keyed by `key.frame_timestamp_micros` (the start of the TOP
sweep) but taken "roughly mid-frame" (dataset.proto); every camera image carries its own vehicle pose at an exact
`pose_timestamp`. The offset d puts the vehicle_pose positions on the path of the image poses: it minimises the mean
squared distance between each frame's position and the image poses' positions interpolated (piecewise linear in
time) at key + d. A grid over the search window finds the best cell and Gauss-Newton refines it. The offset is not
observable when the vehicle barely moves, or when too few frames overlap the images in time.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SEARCH_WINDOW_MS = (-100.0, 200.0)
GRID_STEP_MS = 0.5
MIN_SPEED_MPS = 0.5  # below it (mean over the frames used) a few millimetres of noise move the offset by ms


@dataclass(frozen=True)
class OffsetEstimate:
    """The estimated offset (ns, whole microseconds), or None with the reason; the frames and image poses used and
    the frames' distance to the image path at the estimate (cm)."""

    offset_ns: int | None
    frames: int
    images: int
    residual_cm: dict[str, float]
    reason: str | None = None


def _image_path(image_ns: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Image samples in time order, one per distinct time (positions of equal times averaged)."""
    order = np.argsort(image_ns, kind="stable")
    t, p = image_ns[order], positions[order]
    times, first = np.unique(t, return_index=True)
    sums = np.add.reduceat(p, first, axis=0)
    counts = np.diff(np.r_[first, len(t)])[:, None]
    return times, sums / counts


def _interpolate(times: np.ndarray, positions: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Positions on the piecewise-linear path at `query` (inside the path's time range)."""
    s = (times - times[0]).astype(np.float64)
    q = (query - times[0]).astype(np.float64)
    return np.stack([np.interp(q, s, positions[:, k]) for k in range(3)], axis=-1)


def _slopes(times: np.ndarray, positions: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Velocity (m/ns) of the path's segment holding each query time."""
    k = np.clip(np.searchsorted(times, query, side="right") - 1, 0, len(times) - 2)
    return (positions[k + 1] - positions[k]) / (times[k + 1] - times[k]).astype(np.float64)[:, None]


def estimate_offset(key_ns: np.ndarray, vehicle_positions: np.ndarray, image_ns: np.ndarray,
                    image_positions: np.ndarray, window_ms: tuple[float, float] = SEARCH_WINDOW_MS,
                    step_ms: float = GRID_STEP_MS, min_speed_mps: float = MIN_SPEED_MPS) -> OffsetEstimate:
    """The offset d (vehicle pose time - frame key) that best puts `vehicle_positions` (F, 3), at `key_ns` + d, on
    the path of `image_positions` (N, 3) at `image_ns` (see the module docstring)."""
    key_ns = np.asarray(key_ns, np.int64)
    p_v = np.asarray(vehicle_positions, np.float64).reshape(-1, 3)
    finite = np.isfinite(p_v).all(axis=1)  # a non-finite vehicle pose is reported where the trajectory is built
    key_ns, p_v = key_ns[finite], p_v[finite]
    ok = np.isfinite(np.asarray(image_positions, np.float64)).all(axis=1)
    none = {"rms": 0.0, "max": 0.0}
    if ok.sum() < 2:
        return OffsetEstimate(None, 0, int(ok.sum()), none, "fewer than two image poses")
    times, path = _image_path(np.asarray(image_ns, np.int64)[ok], np.asarray(image_positions, np.float64)[ok])
    if len(times) < 2:
        return OffsetEstimate(None, 0, int(ok.sum()), none, "all image poses share one time")
    step = int(round(step_ms * 1e6))
    grid = np.arange(int(round(window_ms[0] * 1e6)), int(round(window_ms[1] * 1e6)) + 1, step, dtype=np.int64)
    q = key_ns[None, :] + grid[:, None]  # (D, F)
    inside = (q >= times[0]) & (q <= times[-1])
    count = inside.sum(axis=1)
    P = _interpolate(times, path, np.clip(q, times[0], times[-1]).reshape(-1)).reshape(*q.shape, 3)
    sq = np.where(inside, ((P - p_v[None]) ** 2).sum(axis=-1), 0.0)
    eligible = count >= max(2, int(np.ceil(0.5 * count.max())))
    if not eligible.any():
        return OffsetEstimate(None, int(count.max()), len(times), none,
                              "fewer than two frames overlap the image poses in time")
    cost = np.where(eligible, sq.sum(axis=1) / np.maximum(count, 1), np.inf)
    best = int(np.argmin(cost))
    used = inside[best]
    keys = key_ns[used]
    d = float(grid[best])
    speed = np.linalg.norm(_slopes(times, path, keys + int(d)), axis=1) * 1e9
    if float(np.mean(speed)) < min_speed_mps:
        return OffsetEstimate(None, int(used.sum()), len(times), none,
                              f"the vehicle barely moves (mean {np.mean(speed):.2f} m/s): the offset is not "
                              "observable")
    d = _refine(times, path, keys, p_v[used], d, float(grid[0]), float(grid[-1]))
    offset_ns = int(round(d / 1000.0)) * 1000
    q_used = np.clip(keys + offset_ns, times[0], times[-1])
    dist = np.linalg.norm(_interpolate(times, path, q_used) - p_v[used], axis=1) * 100.0
    return OffsetEstimate(offset_ns, int(used.sum()), len(times),
                          {"rms": float(np.sqrt(np.mean(dist ** 2))), "max": float(dist.max())})


def _refine(times: np.ndarray, path: np.ndarray, keys: np.ndarray, p_v: np.ndarray, d: float, lo: float,
            hi: float) -> float:
    """Gauss-Newton on the offset (ns) from the grid's best `d`, with the frames of that cell; kept only if the
    cost does not rise."""

    def cost(x: float) -> float:
        q = np.clip(keys + int(round(x)), times[0], times[-1])
        return float(((_interpolate(times, path, q) - p_v) ** 2).sum())

    start, start_cost = d, cost(d)
    for _ in range(50):
        q = np.clip(keys + int(round(d)), times[0], times[-1])
        r = p_v - _interpolate(times, path, q)
        v = _slopes(times, path, q)
        denom = float((v * v).sum())
        if denom <= 0.0:
            break
        delta = float((v * r).sum()) / denom
        d = min(max(d + delta, lo), hi)
        if abs(delta) < 1.0:
            break
    return d if cost(d) <= start_cost else start
