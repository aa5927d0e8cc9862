"""Continuous pose interpolation: linear in translation, SLERP in rotation (the seed paper's trajectory model)."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import DriveposeError
from . import se3

OUTSIDE_POLICIES = ("raise", "clamp", "extrapolate")


def interpolate_poses(
    timestamps_ns: np.ndarray,
    T_world_from_x: np.ndarray,
    query_ns: np.ndarray,
    outside: str = "raise",
    where: str = "trajectory",
) -> np.ndarray:
    """Poses at `query_ns` from samples `(timestamps_ns, T_world_from_x)`.

    `outside` says what happens to query times outside [first, last] sample: `"raise"` (default) raises a
    `DriveposeError` naming the offending time, `"clamp"` holds the first/last pose, `"extrapolate"` continues
    the first/last segment at its constant velocity (linear translation, constant angular rate): the few
    milliseconds a sensor's time offset or a rolling shutter's row reach past the ends.
    """
    if outside not in OUTSIDE_POLICIES:
        raise ValueError(f"outside must be one of {OUTSIDE_POLICIES}, got {outside!r}")
    t = np.asarray(timestamps_ns, dtype=np.int64)
    q = np.atleast_1d(np.asarray(query_ns, dtype=np.int64))
    T = np.asarray(T_world_from_x, dtype=np.float64)
    if len(t) == 0:
        raise DriveposeError("cannot interpolate an empty trajectory", where)
    out_of_range = (q < t[0]) | (q > t[-1])
    if out_of_range.any() and outside == "raise":
        bad = int(q[out_of_range][0])
        raise DriveposeError(
            f"time {bad} ns is outside the trajectory's range [{int(t[0])}, {int(t[-1])}] ns",
            where,
            "query times inside the range, or pass outside='clamp' to hold the end poses",
        )
    q_clamped = np.clip(q, t[0], t[-1])
    if len(t) == 1:
        return np.repeat(T[:1], len(q), axis=0)
    # Work in float seconds relative to the first sample: int64 ns -> float64 keeps sub-ns precision here.
    ts = (t - t[0]).astype(np.float64) * 1e-9
    qs = (q_clamped - t[0]).astype(np.float64) * 1e-9
    idx = np.clip(np.searchsorted(ts, qs, side="right") - 1, 0, len(ts) - 2)
    alpha = (qs - ts[idx]) / (ts[idx + 1] - ts[idx])
    translation = (1.0 - alpha)[:, None] * T[idx, :3, 3] + alpha[:, None] * T[idx + 1, :3, 3]
    rotations = _slerp(T[:, :3, :3], idx, alpha)
    # Exact samples are returned bit-for-bit (SLERP round trips are only accurate to ~1e-16).
    out = se3.make(rotations, translation)
    exact = np.isin(q_clamped, t)
    if exact.any():
        out[exact] = T[np.searchsorted(t, q_clamped[exact])]
    if outside == "extrapolate" and out_of_range.any():
        out[out_of_range] = _extrapolate(t, T, q[out_of_range])
    return out


def _slerp(R: np.ndarray, idx: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """(N, 3, 3) SLERP between rotations R[idx] and R[idx + 1] at fractions `alpha`, the formula of scipy's `Slerp`
    (R_i exp(alpha log(R_i^-1 R_i+1))) on the queried segments only: a `Slerp` over the whole trajectory converts
    every sample on every call, which made each lookup cost the drive's length (quadratic over a drive)."""
    if len(idx) == 0:
        return np.zeros((0, 3, 3))
    segments, inverse = np.unique(idx, return_inverse=True)
    start = Rotation.from_matrix(R[segments])
    delta = (start.inv() * Rotation.from_matrix(R[segments + 1])).as_rotvec()
    inverse = inverse.reshape(-1)
    return (start[inverse] * Rotation.from_rotvec(alpha[:, None] * delta[inverse])).as_matrix()


def _extrapolate(t: np.ndarray, T: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Poses at times `q` outside [t[0], t[-1]], on the end segment's constant velocity (two or more samples)."""
    before = q < t[0]
    i0 = np.where(before, 0, len(t) - 2)  # the end segment [i0, i0 + 1]
    anchor = np.where(before, 0, len(t) - 1)
    span = (t[i0 + 1] - t[i0]).astype(np.float64)
    a = (q - t[anchor]).astype(np.float64) / span  # segments past the anchor (negative before the start)
    rotvec = Rotation.from_matrix(T[i0, :3, :3].transpose(0, 2, 1) @ T[i0 + 1, :3, :3]).as_rotvec()
    R = T[anchor, :3, :3] @ Rotation.from_rotvec(a[:, None] * rotvec).as_matrix()
    translation = T[anchor, :3, 3] + a[:, None] * (T[i0 + 1, :3, 3] - T[i0, :3, 3])
    return se3.make(R, translation)
