"""Errors against ground truth per (pose set, subsequence), and how well proxy metrics follow them.

True error of a pose set on a subsequence (the number the vote is checked against, `TRUE_ERROR`):
the mean, over every frame of every sensor inside the subsequence, of
`translation error (m) + w x rotation error (deg)` of `T_world_from_sensor` against the reference, with
w = `rotation_weight_m_per_deg` (0.1 m/deg by default). `absolute` uses the
poses as stored; `aligned` first applies the rigid transform that best maps the pose set's rig poses of the
subsequence onto the reference's (`drivepose.compare.align_poses`), because the ground-truth-free metrics cannot see a
rigid motion of a whole subsequence. The other columns come from `drivepose.compare`: mean extrinsic rotation /
translation error over the subsequence's sensors, rig ATE and rotation RMSE (no alignment) at the `original` rig
timestamps of the subsequence.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from .leaderboard import MetricInfo

TRUE_ERROR = "true_error"


def true_metrics(weight: float, mode: str) -> dict[str, MetricInfo]:
    what = f"mean over the subsequence's sensor frames of translation error (m) + {weight:g} m/deg x rotation error " \
           f"(deg) of T_world_from_sensor" + (" after rigid alignment of the subsequence" if mode == "aligned" else "")
    return {TRUE_ERROR: MetricInfo(TRUE_ERROR, "m", False, "true", "true", what),
            "extrinsic_rotation_deg": MetricInfo("extrinsic_rotation_deg", "deg", False, "true", "true",
                                                 "mean over the subsequence's sensors of the T_rig_from_sensor "
                                                 "rotation error"),
            "extrinsic_translation_m": MetricInfo("extrinsic_translation_m", "m", False, "true", "true",
                                                  "mean over the subsequence's sensors of the T_rig_from_sensor "
                                                  "translation error"),
            "ate_rmse_m": MetricInfo("ate_rmse_m", "m", False, "true", "true", "rig ATE RMSE, no alignment"),
            "rotation_rmse_deg": MetricInfo("rotation_rmse_deg", "deg", False, "true", "true",
                                            "rig rotation error RMSE, no alignment")}


def true_errors(scene: Any, estimate: Any, reference: Any, subsequence: Any, weight: float = 0.1,
                mode: str = "absolute") -> dict[str, float | None]:
    """The true-error columns of `estimate` against `reference` on `subsequence` (None: the whole scene)."""
    from ..compare import align_poses, trajectory_errors
    from ..geometry import se3
    from ..model import Trajectory

    def inside(t: np.ndarray) -> np.ndarray:
        keep = np.ones(len(t), bool) if subsequence is None else subsequence.contains(t)
        for ps in (estimate, reference):
            keep &= (t >= ps.trajectory.start_ns) & (t <= ps.trajectory.end_ns)
        return keep

    t_rig = scene.pose_set("original").trajectory.timestamps_ns
    t_rig = t_rig[inside(t_rig)]
    out: dict[str, float | None] = {k: None for k in true_metrics(weight, mode)}
    if len(t_rig) == 0:
        return out
    T_est_rig = estimate.T_world_from_rig(t_rig, outside="clamp")
    T_ref_rig = reference.T_world_from_rig(t_rig, outside="clamp")
    T_align = align_poses(T_est_rig, T_ref_rig) if mode == "aligned" else np.eye(4)
    per_frame = []
    ext_rot, ext_trans = [], []
    for s in scene.sensors:
        if s not in estimate.extrinsics or s not in reference.extrinsics:
            continue
        t = scene.frames(s).timestamps_ns
        t = t[inside(t)]
        if len(t) == 0:
            continue
        rot, trans = se3.relative_error(T_align @ estimate.T_world_from_sensor(s, t, outside="clamp"),
                                        reference.T_world_from_sensor(s, t, outside="clamp"))
        per_frame.append(np.asarray(trans) + weight * np.asarray(rot))
        r, tr = se3.relative_error(estimate.T_rig_from_sensor(s), reference.T_rig_from_sensor(s))
        ext_rot.append(float(r))
        ext_trans.append(float(tr))
    if per_frame:
        out[TRUE_ERROR] = float(np.mean(np.concatenate(per_frame)))
        out["extrinsic_rotation_deg"] = float(np.mean(ext_rot))
        out["extrinsic_translation_m"] = float(np.mean(ext_trans))
    traj = trajectory_errors(Trajectory(t_rig, T_est_rig), reference.trajectory)
    out["ate_rmse_m"] = float(traj["ate_rmse_m"])
    out["rotation_rmse_deg"] = float(traj["rotation_rmse_deg"])
    return out


def spearman(x: Sequence[float], y: Sequence[float]) -> dict[str, Any]:
    """Spearman rank correlation (scipy.stats.spearmanr) with n; rho None (and a reason) when undefined."""
    n = len(x)
    if n < 3:
        return {"rho": None, "p_value": None, "n": n, "reason": "fewer than 3 pairs"}
    if len(set(np.round(x, 12))) < 2 or len(set(np.round(y, 12))) < 2:
        return {"rho": None, "p_value": None, "n": n, "reason": "constant values"}
    from scipy.stats import spearmanr

    res = spearmanr(np.asarray(x, float), np.asarray(y, float))
    rho, p = float(res.statistic), float(res.pvalue)
    return {"rho": rho if math.isfinite(rho) else None, "p_value": p if math.isfinite(p) else None, "n": n,
            "reason": None}


__all__ = ["TRUE_ERROR", "true_metrics", "true_errors", "spearman"]
