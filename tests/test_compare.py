"""Ground-truth comparison: extrinsic errors, ATE (raw and aligned), RPE, per-sensor errors."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scene_helpers import extrinsics, rig_trajectory
from scipy.spatial.transform import Rotation

from drivepose.compare import (
    align_rigid,
    compare_pose_sets,
    extrinsic_summary,
    rig_spread,
    subsequence_trajectory_errors,
    summary_stats,
    trajectory_errors,
)
from drivepose.errors import DriveposeError
from drivepose.geometry import se3
from drivepose.model import PoseSet, Subsequence, Trajectory

SENSORS = ["cam_0", "cam_1", "cam_2"]


def reference(n=40, yaw_rate=0.3):
    traj = rig_trajectory(n, speed_mps=10.0, yaw_rate=yaw_rate)
    return PoseSet("ground_truth", "lidar", extrinsics(SENSORS, "lidar"), traj)


def with_trajectory(ps: PoseSet, T: np.ndarray, name="estimate", t=None) -> PoseSet:
    t = ps.trajectory.timestamps_ns if t is None else t
    return PoseSet(name, ps.reference_sensor, {k: v.copy() for k, v in ps.extrinsics.items()}, Trajectory(t, T))


def test_identical_pose_sets_have_zero_error():
    ref = reference()
    res = compare_pose_sets(ref.copy("estimate"), ref)
    json.dumps(res, allow_nan=False)  # JSON-ready
    assert res["estimate"] == "estimate" and res["reference"] == "ground_truth"
    assert set(res["extrinsics"]) == {"lidar", *SENSORS}
    assert all(v == {"rotation_deg": 0.0, "translation_m": 0.0} for v in res["extrinsics"].values())
    tr = res["trajectory"]
    assert tr["frames"] == 40 and tr["frames_outside_reference"] == 0 and tr["rpe_pairs"] == 39
    for key in ("ate_rmse_m", "ate_max_m", "ate_aligned_rmse_m", "rpe_translation_rmse_m", "rpe_rotation_rmse_deg",
                "rotation_rmse_deg"):
        assert tr[key] == pytest.approx(0.0, abs=1e-9), key
    assert res["sensors"]["cam_1"]["frames"] == 40 and res["sensors"]["cam_1"]["rotation_deg_max"] < 1e-9


def test_injected_extrinsic_deltas_come_back_exactly():
    ref = reference()
    est = ref.copy("estimate")
    rng = np.random.default_rng(3)
    injected = {"cam_0": (0.5, 0.05), "cam_1": (2.0, 0.0), "cam_2": (1e-3, 0.2), "lidar": (0.0, 0.0)}
    for s, (deg, m) in injected.items():
        est.extrinsics[s] = ref.extrinsics[s] @ se3.random_perturbation(rng, deg, m)
    res = compare_pose_sets(est, ref)
    for s, (deg, m) in injected.items():
        assert res["extrinsics"][s]["rotation_deg"] == pytest.approx(deg, abs=1e-9)
        assert res["extrinsics"][s]["translation_m"] == pytest.approx(m, abs=1e-9)
    assert res["trajectory"]["ate_rmse_m"] == 0.0
    # the world-frame sensor errors see the extrinsic error too
    assert res["sensors"]["cam_1"]["rotation_deg_mean"] == pytest.approx(2.0, abs=1e-9)
    assert res["sensors"]["cam_2"]["translation_m_max"] == pytest.approx(0.2, abs=1e-9)


def test_rigid_transform_of_the_whole_trajectory():
    ref = reference()
    G = se3.make(Rotation.from_euler("zyx", [10, 2, -1], degrees=True).as_matrix(), [5.0, -3.0, 1.0])
    est = with_trajectory(ref, G @ ref.trajectory.T_world_from_x)
    tr = compare_pose_sets(est, ref)["trajectory"]
    assert tr["ate_rmse_m"] > 1.0 and tr["ate_max_m"] >= tr["ate_rmse_m"]
    assert tr["ate_aligned_rmse_m"] == pytest.approx(0.0, abs=1e-9)
    assert tr["ate_aligned_max_m"] == pytest.approx(0.0, abs=1e-9)
    assert tr["rotation_aligned_rmse_deg"] == pytest.approx(0.0, abs=1e-7)
    assert tr["rotation_rmse_deg"] == pytest.approx(se3.rotation_angle_deg(G), abs=1e-9)
    # the motion between frames is unchanged by a global transform
    assert tr["rpe_translation_rmse_m"] == pytest.approx(0.0, abs=1e-9)
    assert tr["rpe_rotation_rmse_deg"] == pytest.approx(0.0, abs=1e-7)
    assert tr["alignment"]["rotation_deg"] == pytest.approx(se3.rotation_angle_deg(G), abs=1e-7)


def test_constant_world_offset():
    ref = reference()
    T = ref.trajectory.T_world_from_x.copy()
    T[:, :3, 3] += [0.3, -0.4, 0.0]  # 0.5 m
    tr = compare_pose_sets(with_trajectory(ref, T), ref)["trajectory"]
    for key in ("ate_rmse_m", "ate_mean_m", "ate_max_m"):
        assert tr[key] == pytest.approx(0.5, abs=1e-9)
    assert tr["ate_aligned_rmse_m"] == pytest.approx(0.0, abs=1e-9)
    assert tr["rpe_translation_rmse_m"] == pytest.approx(0.0, abs=1e-9)
    assert tr["rotation_rmse_deg"] == 0.0


def test_constant_offset_in_the_rig_frame():
    ref = reference()
    offset = se3.make(np.eye(3), [0.2, 0.0, 0.0])  # e.g. a wrong lever arm
    tr = compare_pose_sets(with_trajectory(ref, ref.trajectory.T_world_from_x @ offset), ref)["trajectory"]
    assert tr["ate_rmse_m"] == pytest.approx(0.2, abs=1e-9) and tr["ate_max_m"] == pytest.approx(0.2, abs=1e-9)
    # on a curve the offset turns with the heading: it changes the relative motion and is not a rigid transform
    # of the positions (on this circular arc it is nearly one: a rotation plus a 0.01 % change of radius)
    assert tr["rpe_translation_rmse_m"] > 1e-3
    assert 1e-5 < tr["ate_aligned_rmse_m"] < 0.01


def test_rpe_of_a_local_error():
    ref = reference()
    T = ref.trajectory.T_world_from_x.copy()
    T[20] = T[20] @ se3.make(Rotation.from_euler("z", 1.0, degrees=True).as_matrix(), [0.1, 0, 0])
    tr = compare_pose_sets(with_trajectory(ref, T), ref)["trajectory"]
    assert tr["rpe_rotation_max_deg"] == pytest.approx(1.0, abs=1e-9)
    assert tr["rpe_rotation_rmse_deg"] == pytest.approx(np.sqrt(2 / 39), abs=1e-9)  # two pairs see 1 degree
    assert tr["ate_max_m"] == pytest.approx(0.1, abs=1e-12)
    assert tr["ate_rmse_m"] == pytest.approx(0.1 / np.sqrt(40), abs=1e-12)


def test_rpe_over_a_distance():
    ref = reference(yaw_rate=0.0)  # straight, 1 m per frame
    T = ref.trajectory.T_world_from_x.copy()
    T[:, 0, 3] += np.arange(40) * 0.01  # 1 % scale drift along the path
    tr = trajectory_errors(Trajectory(ref.trajectory.timestamps_ns, T), ref.trajectory, rpe_delta_m=10.0)
    d = tr["rpe_distance"]
    assert d["delta_m"] == 10.0 and d["pairs"] == 30
    assert d["translation_rmse_m"] == pytest.approx(0.1, abs=1e-9)
    assert d["translation_percent"] == pytest.approx(1.0, abs=1e-6)
    assert tr["rpe_translation_rmse_m"] == pytest.approx(0.01, abs=1e-9)
    with pytest.raises(DriveposeError, match="rpe_delta_m"):
        trajectory_errors(ref.trajectory, ref.trajectory, rpe_delta_m=0)


def test_estimate_timestamps_and_overlap():
    ref = reference()
    t_ref = ref.trajectory.timestamps_ns
    # estimate sampled between reference samples, starting 1 ns (< tolerance) early and running past the end
    t_est = np.r_[t_ref[0] - 1, (t_ref[:-1] + t_ref[1:]) // 2, t_ref[-1] + 10_000_000, t_ref[-1] + 20_000_000]
    T_est = ref.trajectory.at(np.clip(t_est, t_ref[0], t_ref[-1]), outside="clamp")
    est = with_trajectory(ref, T_est, t=t_est)
    tr = compare_pose_sets(est, ref)["trajectory"]
    assert tr["frames"] == 40 and tr["frames_outside_reference"] == 2
    assert tr["ate_max_m"] == pytest.approx(0.0, abs=1e-9)
    later = with_trajectory(ref, ref.trajectory.T_world_from_x, t=t_ref + 10**12)
    with pytest.raises(DriveposeError, match="do not overlap"):
        compare_pose_sets(later, ref)


def test_per_frame_sensor_overrides_are_caught():
    ref = reference()
    est = ref.copy("per_image")
    t = ref.trajectory.timestamps_ns[5:30:2] + 3_000_000  # camera frame times
    T = ref.T_world_from_sensor("cam_0", t)
    T[4] = T[4] @ se3.make(Rotation.from_euler("x", 0.7, degrees=True).as_matrix(), [0.0, 0.05, 0.0])
    est.sensor_trajectories["cam_0"] = Trajectory(t, T)
    res = compare_pose_sets(est, ref)
    assert res["extrinsics"]["cam_0"]["rotation_deg"] == 0.0  # the rig model did not change
    s = res["sensors"]["cam_0"]
    assert s["frames"] == len(t)  # evaluated at the override's frames
    assert s["rotation_deg_max"] == pytest.approx(0.7, abs=1e-9)
    assert s["translation_m_max"] == pytest.approx(0.05, abs=1e-9)
    assert s["rotation_deg_mean"] == pytest.approx(0.7 / len(t), abs=1e-9)
    # explicit frame timestamps: only those inside both pose sets' ranges count
    frames = {"cam_0": np.r_[t[4], t[0] - 10**9], "cam_1": t[:3]}
    res = compare_pose_sets(est, ref, frames_by_sensor=frames)
    assert set(res["sensors"]) == {"cam_0", "cam_1"}
    assert res["sensors"]["cam_0"]["frames"] == 1 and res["sensors"]["cam_0"]["rotation_deg_max"] == pytest.approx(0.7)
    assert res["sensors"]["cam_1"]["translation_m_max"] == pytest.approx(0.0, abs=1e-9)


def test_sensors_in_only_one_pose_set():
    ref = reference()
    ext = {k: v for k, v in ref.extrinsics.items() if k != "cam_2"}
    ext["radar"] = np.eye(4)
    est = PoseSet("estimate", "lidar", ext, ref.trajectory)
    res = compare_pose_sets(est, ref)
    assert res["only_in_estimate"] == ["radar"] and res["only_in_reference"] == ["cam_2"]
    assert "radar" not in res["extrinsics"] and "cam_2" not in res["sensors"]


def test_align_rigid_matches_scipy():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(50, 3)) * 10
    R = Rotation.random(random_state=4)
    q = R.apply(p) + [1.0, 2.0, 3.0]
    T = align_rigid(p, q)
    np.testing.assert_allclose(T[:3, :3], R.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [1.0, 2.0, 3.0], atol=1e-10)
    assert se3.is_rigid(T)
    # noisy: same answer as scipy's align_vectors on centred points
    qn = q + rng.normal(size=q.shape) * 0.1
    R_scipy, _ = Rotation.align_vectors(qn - qn.mean(0), p - p.mean(0))
    np.testing.assert_allclose(align_rigid(p, qn)[:3, :3], R_scipy.as_matrix(), atol=1e-10)
    # never a reflection, even for planar or collinear input
    flat = p.copy()
    flat[:, 2] = 0
    assert np.linalg.det(align_rigid(flat, flat * [1, 1, -1])[:3, :3]) == pytest.approx(1.0)
    assert se3.is_rigid(align_rigid(p[:1], q[:1]))
    with pytest.raises(DriveposeError):
        align_rigid(p, q[:10])


def test_extrinsic_summary_over_sensors():
    ref = reference()
    est = ref.copy("estimate")
    rng = np.random.default_rng(5)
    for s, (deg, m) in {"cam_0": (0.5, 0.01), "cam_1": (1.0, 0.04), "cam_2": (3.0, 0.02)}.items():
        est.extrinsics[s] = ref.extrinsics[s] @ se3.random_perturbation(rng, deg, m)
    res = compare_pose_sets(est, ref)
    summary = extrinsic_summary(res["extrinsics"], exclude=[ref.reference_sensor])
    assert summary["sensors"] == 3
    assert summary["rotation_deg"] == pytest.approx({"median": 1.0, "mean": 1.5, "max": 3.0})
    assert summary["translation_m"] == pytest.approx({"median": 0.02, "mean": 0.07 / 3, "max": 0.04})
    # the exact-identity reference sensor would pull the median down
    assert extrinsic_summary(res["extrinsics"])["rotation_deg"]["median"] == pytest.approx(0.75)
    with pytest.raises(DriveposeError):
        extrinsic_summary(res["extrinsics"], exclude=[*SENSORS, "lidar"])
    with pytest.raises(DriveposeError):
        summary_stats([])


def test_subsequence_trajectory_errors_align_each_subsequence():
    ref = reference(n=40)
    t = ref.trajectory.timestamps_ns
    T = ref.trajectory.T_world_from_x.copy()
    # one rigid offset on the first half, another on the second: each half alone aligns exactly
    T[:20] = se3.make(Rotation.from_euler("z", 1.0, degrees=True).as_matrix(), [0.3, 0.0, 0.0]) @ T[:20]
    T[20:] = se3.make(np.eye(3), [0.0, -0.2, 0.1]) @ T[20:]
    est = with_trajectory(ref, T)
    subs = [Subsequence("000", int(t[0]), int(t[19]), 0.0, 0, 19),
            Subsequence("001", int(t[20]), int(t[39]), 0.0, 20, 39),
            Subsequence("002", int(t[-1]) + 10**9, int(t[-1]) + 2 * 10**9, 0.0, 40, 50)]
    res = subsequence_trajectory_errors(est.trajectory, ref.trajectory, subs)
    assert set(res) == {"000", "001"}  # no sample of the estimate in 002
    assert res["000"]["frames"] == 20 and res["001"]["frames"] == 20
    for sub in ("000", "001"):
        assert res[sub]["ate_aligned_rmse_m"] == pytest.approx(0.0, abs=1e-6)
        assert res[sub]["ate_rmse_m"] > 0.05
    whole = trajectory_errors(est.trajectory, ref.trajectory)
    assert whole["ate_aligned_rmse_m"] > 0.05  # one alignment cannot fit both halves


def test_rig_spread_of_per_frame_overrides():
    ref = reference()
    frames = {s: ref.trajectory.timestamps_ns[:-1:3] + 2_000_000 for s in SENSORS}
    assert all(v["rotation_deg_rms"] == pytest.approx(0.0, abs=1e-9) and
               v["translation_m_rms"] == pytest.approx(0.0, abs=1e-9) for v in rig_spread(ref, frames).values())
    est = ref.copy("per_image")
    t = frames["cam_0"]
    T = ref.T_world_from_sensor("cam_0", t)
    signs = np.where(np.arange(len(t)) % 2 == 0, 1.0, -1.0)
    for i, sign in enumerate(signs):  # +-0.4 deg about x and +-3 cm along y, alternating: spread 0.4 deg / 3 cm
        T[i] = T[i] @ se3.make(Rotation.from_euler("x", sign * 0.4, degrees=True).as_matrix(), [0.0, sign * 0.03, 0.0])
    est.sensor_trajectories["cam_0"] = Trajectory(t, T)
    spread = rig_spread(est, frames)
    assert spread["cam_0"]["frames"] == len(t)
    # the mean of an odd number of alternating signs is off zero by 1/n of the step
    assert spread["cam_0"]["rotation_deg_rms"] == pytest.approx(0.4, rel=0.05)
    assert spread["cam_0"]["translation_m_rms"] == pytest.approx(0.03, rel=0.05)
    assert spread["cam_1"]["rotation_deg_rms"] == pytest.approx(0.0, abs=1e-9)
