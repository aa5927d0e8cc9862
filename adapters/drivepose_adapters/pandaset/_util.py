"""Helpers of the PandaSet adapter not in `drivepose_adapters.common`: the rig average and its spread, and the
export-tree helper."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

import numpy as np

from drivepose.geometry import se3


# --- rig -----------------------------------------------------------------------------------------------------
def chordal_mean_rotation(R: np.ndarray) -> np.ndarray:
    """The rotation closest (Frobenius norm) to the mean of rotations (N, 3, 3)."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64).sum(axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def robust_mean_transform(T: np.ndarray, k: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Robust average of rigid transforms (N, 4, 4): chordal mean rotation and mean translation of the inliers,
    the transforms within `k` robust sigmas (1.4826 x MAD) of a first estimate (chordal mean rotation, median
    translation) in angle and in distance. Returns (T_mean, inlier mask)."""
    T = np.asarray(T, dtype=np.float64)
    R, t = T[:, :3, :3], T[:, :3, 3]
    R0, t0 = chordal_mean_rotation(R), np.median(t, axis=0)
    angle = np.atleast_1d(se3.rotation_angle_deg(np.swapaxes(R0, -1, -2)[None] @ R))
    dist = np.linalg.norm(t - t0, axis=1)
    inliers = np.ones(len(T), bool)
    for x, floor in ((angle, 1e-6), (dist, 1e-6)):  # floors: deg, m (identical inputs keep all)
        inliers &= x <= max(k * 1.4826 * float(np.median(x)), floor)
    if not inliers.any():
        inliers[:] = True
    return se3.make(chordal_mean_rotation(R[inliers]), t[inliers].mean(axis=0)), inliers


def spread(T: np.ndarray, T_reference: np.ndarray) -> dict[str, dict[str, float]]:
    """How far transforms (N, 4, 4) are from `T_reference`: rotation (deg) and translation (cm), median/rms/max."""
    rot, trans = se3.relative_error(np.asarray(T, dtype=np.float64), np.asarray(T_reference, dtype=np.float64))

    def stats(x: np.ndarray) -> dict[str, float]:
        x = np.atleast_1d(x)
        if len(x) == 0:
            return {"median": 0.0, "rms": 0.0, "max": 0.0}
        return {"median": float(np.median(x)), "rms": float(np.sqrt(np.mean(x ** 2))), "max": float(np.max(x))}

    return {"rotation_deg": stats(rot), "translation_cm": stats(np.atleast_1d(trans) * 100.0)}


def format_spread(name: str, s: dict[str, dict[str, float]]) -> str:
    r, t = s["rotation_deg"], s["translation_cm"]
    return f"{name} {r['median']:.3f}° / {t['median']:.2f} cm (max {r['max']:.3f}° / {t['max']:.2f} cm)"


# --- export --------------------------------------------------------------------------------------------------
def link_tree(source: Path, target: Path, written: Iterable[Path]) -> int:
    """Fill `target` with symlinks to everything under `source` except the `written` paths (relative, already
    written): folders that hold written files are real folders, everything else is one symlink. Returns the
    number of links."""
    written = {Path(p) for p in written}
    keep_dirs = {parent for p in written for parent in p.parents if parent != Path(".")}
    count = 0

    def walk(rel: Path) -> None:
        nonlocal count
        for entry in sorted(os.scandir(source / rel), key=lambda e: e.name):
            r = rel / entry.name
            if r in written:
                continue
            if r in keep_dirs:
                (target / r).mkdir(parents=True, exist_ok=True)
                walk(r)
            else:
                (target / r).parent.mkdir(parents=True, exist_ok=True)
                os.symlink(Path(entry.path).resolve(), target / r)
                count += 1

    walk(Path("."))
    return count
