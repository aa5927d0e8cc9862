"""`nerfacto` optimizer (per-image pose corrections, camera RGB only): conformance, the nerfstudio parametrisation,
proposal sampling, the per-frame output with its derived extrinsic and spread, accuracy on a perturbed tiny scene,
the NaN guard, and checkpoint/resume.

Tests assert behaviour, not speed or benchmark accuracy (benchmarks/accuracy.py measures those).
"""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from scene_helpers import Interrupt as _Interrupt  # noqa: E402  (tests/scene_helpers.py)
from scene_helpers import InterruptingProgress  # noqa: E402

from drivepose.cli.main import main  # noqa: E402
from drivepose.config import build_config  # noqa: E402
from drivepose.errors import ConfigError, OptimizerDivergedError  # noqa: E402
from drivepose.format.v1 import open_scene  # noqa: E402
from drivepose.geometry import se3  # noqa: E402
from drivepose.model import Trajectory  # noqa: E402
from drivepose.nerf import proposal  # noqa: E402
from drivepose.progress import NullProgress  # noqa: E402
from drivepose.testing import check_optimizer, check_registered  # noqa: E402
from drivepose_optimizers.nerfacto import NerfactoOptimizer  # noqa: E402
from drivepose_optimizers.nerfacto.camera_opt import ImagePoseCorrection, apply_in_world  # noqa: E402
from drivepose_optimizers.nerfacto.optimizer import pose_lr  # noqa: E402
from drivepose_optimizers.nerfacto.output import build_pose_set, mean_extrinsic  # noqa: E402

# Small everything: these check wiring, not accuracy.
FAST = ["device=cpu", "iterations=10", "camera_rays=128", "sampling.proposal_samples=[8,8]",
        "sampling.camera_samples=8", "field.cell_sizes_m=[1.6,0.4]", "field.plane_channels=4", "field.hidden=16",
        "box.along_m=25", "box.lateral_m=12", "box.above_m=10", "execution.checkpoint_every=5", "execution.log_every=5"]


def config(*overrides: str) -> NerfactoOptimizer.Config:
    return build_config(NerfactoOptimizer.Config, {}, [*FAST, *overrides])


@pytest.fixture(scope="module")
def scene(tiny_scene_master):
    return open_scene(tiny_scene_master)


@pytest.fixture(scope="module")
def conformance_result(tiny_scene_master):
    check_registered("optimizer", "nerfacto", NerfactoOptimizer)
    return check_optimizer(NerfactoOptimizer, tiny_scene_master, overrides=FAST, max_seconds=120)


# --- conformance and output -----------------------------------------------------------------------------------
def test_conformance_kit(conformance_result):
    record = conformance_result.record
    assert record["method"] == "nerfacto" and record["wall_time_s"] > 0
    assert set(record["subsequences"]) == {"000", "001"}
    assert all(s["iterations"] == 10 and s["log"] for s in record["subsequences"].values())


def test_output_has_per_frame_camera_poses_and_a_derived_extrinsic_with_its_spread(scene, conformance_result):
    init = scene.pose_set("original")
    ps, record = conformance_result.pose_set, conformance_result.record
    # the rig and the reference LiDAR keep their poses
    np.testing.assert_array_equal(ps.trajectory.T_world_from_x, init.trajectory.T_world_from_x)
    np.testing.assert_array_equal(ps.extrinsics["lidar_top"], init.extrinsics["lidar_top"])
    subs = scene.subsequences()
    for cam in scene.cameras():
        ts = scene.frames(cam).timestamps_ns
        traj = ps.sensor_trajectories[cam]
        np.testing.assert_array_equal(traj.timestamps_ns, ts)
        inside = np.any([s.contains(ts) for s in subs], axis=0)
        T0 = init.T_world_from_sensor(cam, ts)
        moved = se3.relative_error(traj.T_world_from_x, T0)
        assert (moved[0][inside] > 0).all() or (moved[1][inside] > 0).all()  # every image has its own correction
        np.testing.assert_allclose(traj.T_world_from_x[~inside], T0[~inside], atol=1e-12)  # outside: unchanged
        # the extrinsic is the mean of what each corrected frame implies; the record holds their spread
        implied = se3.inverse(init.T_world_from_rig(ts[inside])) @ traj.T_world_from_x[inside]
        T_mean, spread = mean_extrinsic(implied)
        np.testing.assert_allclose(ps.extrinsics[cam], T_mean, atol=1e-9)
        rec = record["rig_spread"][cam]
        assert rec["frames"] == int(inside.sum())
        assert rec["rotation_std_deg"] == pytest.approx(spread["rotation_std_deg"])
        assert rec["translation_std_cm"] == pytest.approx(spread["translation_std_cm"])
        assert rec["rotation_std_deg"] > 0 and rec["translation_std_cm"] > 0  # per-image: the rig is broken


def test_mean_extrinsic_and_spread_of_known_offsets():
    T = se3.make(np.eye(3), [1.0, 0.0, 1.5])
    a = np.radians(0.5)
    offsets = [se3.from_rotvec_translation(np.array([0.0, 0.0, s * a]), np.array([s * 0.02, 0.0, 0.0]))
               for s in (-1.0, 1.0)]
    T_mean, spread = mean_extrinsic(np.stack([T @ o for o in offsets]))
    np.testing.assert_allclose(T_mean, T, atol=1e-12)
    assert spread["rotation_std_deg"] == pytest.approx(0.5) and spread["translation_std_cm"] == pytest.approx(2.0)
    _, none = mean_extrinsic(np.stack([T, T, T]))
    assert none["rotation_std_deg"] < 1e-6 and none["translation_std_cm"] < 1e-9


# --- parametrisation ---------------------------------------------------------------------------------------------
def test_correction_acts_in_the_world_frame_about_the_camera_centre():
    """nerfstudio SO3xR3 `apply_to_raybundle`: origin + t, direction rotated by exp(phi); zero = identity."""
    torch.manual_seed(0)
    T = torch.as_tensor(se3.make(se3.from_rotvec_translation(np.array([0.1, -0.2, 0.3]), np.zeros(3))[:3, :3],
                                 [4.0, -2.0, 1.0]), dtype=torch.float64)[None]
    corr = ImagePoseCorrection(1).double()
    assert torch.equal(corr.apply(T), T)
    with torch.no_grad():
        corr.params[0] = torch.tensor([0.1, 0.2, -0.3, 0.0, 0.0, np.pi / 2], dtype=torch.float64)
    T_new = corr.apply(T)[0]
    d_cam = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    Rz = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=torch.float64)
    torch.testing.assert_close(T_new[:3, 3], T[0, :3, 3] + torch.tensor([0.1, 0.2, -0.3], dtype=torch.float64))
    torch.testing.assert_close(T_new[:3, :3] @ d_cam, Rz @ (T[0, :3, :3] @ d_cam))
    # the same correction expressed on world poses through a local frame gives the same world pose
    T_world_from_local = se3.make(se3.from_rotvec_translation(np.array([0.0, 0.0, 0.7]), np.zeros(3))[:3, :3],
                                  [100.0, 50.0, 3.0])
    T_world = T_world_from_local @ T[0].numpy()
    T_world_new = apply_in_world(T_world[None], corr.params.detach().numpy(), T_world_from_local)[0]
    np.testing.assert_allclose(T_world_new, T_world_from_local @ T_new.detach().numpy(), atol=1e-9)
    np.testing.assert_allclose(apply_in_world(T_world[None], np.zeros((1, 6)), T_world_from_local)[0], T_world,
                               atol=1e-12)


def test_regulariser_and_schedule_are_nerfstudios():
    corr = ImagePoseCorrection(2)
    with torch.no_grad():
        corr.params[:] = torch.tensor([[3.0, 4.0, 0.0, 0.0, 0.0, 2.0], [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]])
    # the norms (not squared), averaged over images: 1e-2 * (5 + 1) / 2 + 1e-3 * (2 + 0) / 2
    assert float(corr.regulariser(1e-2, 1e-3).detach()) == pytest.approx(0.03 + 0.001)
    c = NerfactoOptimizer.Config(iterations=10000)
    assert pose_lr(c, 0) == pytest.approx(1e-3) and pose_lr(c, 5000) == pytest.approx(1e-4)
    assert pose_lr(c, 2500) == pytest.approx(np.sqrt(1e-3 * 1e-4)) and pose_lr(c, 9000) == pytest.approx(1e-4)
    assert pose_lr(dataclasses.replace(c, pose=dataclasses.replace(c.pose, warmup=0.1)), 999) == 0.0


def test_zero_pose_learning_rate_returns_the_init_poses(scene):
    """With the corrections frozen at zero, every per-frame pose is the init pose (up to float64 rounding)."""
    init = scene.pose_set("original")
    ps = NerfactoOptimizer(config("iterations=2", "pose.lr=0")).run(scene, init, scene.subsequences(), None,
                                                                  NullProgress()).pose_set
    for cam in scene.cameras():
        ts = scene.frames(cam).timestamps_ns
        np.testing.assert_allclose(ps.sensor_trajectories[cam].T_world_from_x, init.T_world_from_sensor(cam, ts),
                                   atol=1e-9)
        np.testing.assert_allclose(ps.extrinsics[cam], init.extrinsics[cam], atol=1e-9)


# --- proposal sampling -------------------------------------------------------------------------------------------
def test_lindisp_edges_are_sorted_inside_the_range_and_sparser_far_away():
    g = torch.Generator().manual_seed(0)
    near, far = torch.full((50,), 0.5), torch.full((50,), 60.0)
    e = proposal.lindisp_edges(near, far, 32, linear_until_m=5.0, generator=g)
    assert e.shape == (50, 33) and (e[:, 1:] >= e[:, :-1]).all()
    assert torch.allclose(e[:, 0], near) and torch.allclose(e[:, -1], far)
    plain = proposal.lindisp_edges(near[:1], far[:1], 32, 5.0, jitter=False)[0]
    w = plain[1:] - plain[:-1]
    assert w[-1] > 10 * w[0]  # uniform in disparity beyond linear_until_m
    s = torch.linspace(0.0, 1.99, 100)
    assert torch.allclose(proposal.contract_distance(proposal.uncontract_distance(s, 5.0), 5.0), s, atol=1e-4)


def test_resampling_concentrates_samples_at_the_surface():
    """A density pass that sees a wall at 12 m puts most of the final samples within a metre of it."""
    g = torch.Generator().manual_seed(0)
    n = 64
    origins, dirs = torch.zeros(n, 3), torch.tensor([[1.0, 0.0, 0.0]]).expand(n, 3)

    def density(x):  # opaque slab 12..12.5 m along x
        return torch.where((x[:, 0] > 12.0) & (x[:, 0] < 12.5), torch.full_like(x[:, 0], 50.0),
                           torch.zeros_like(x[:, 0]))

    edges = proposal.proposal_edges(density, origins, dirs, torch.full((n,), 0.3), torch.full((n,), 60.0),
                                    [64, 32], 24, linear_until_m=5.0, uniform_mix=0.1, generator=g)
    t, _ = proposal.midpoints(edges)
    near_wall = ((t > 11.0) & (t < 13.5)).float().mean()
    assert edges.shape == (n, 25) and (edges[:, 1:] >= edges[:, :-1]).all()
    assert near_wall > 0.6, f"only {near_wall:.2f} of the samples are near the surface"
    # and a uniform density keeps them spread (uniform PDF in each bin's width)
    spread = proposal.proposal_edges(lambda x: torch.full_like(x[:, 0], 1e-4), origins, dirs, torch.full((n,), 0.3),
                                     torch.full((n,), 60.0), [32], 24, generator=g)
    assert (proposal.midpoints(spread)[0] > 30.0).float().mean() > 0.2


def test_distortion_loss_matches_its_definition():
    g = torch.Generator().manual_seed(1)
    edges = torch.sort(torch.rand(4, 9, generator=g) * 20, dim=-1).values
    w = torch.rand(4, 8, generator=g)
    m = 0.5 * (edges[:, 1:] + edges[:, :-1])
    brute = (w[:, :, None] * w[:, None, :] * (m[:, :, None] - m[:, None, :]).abs()).sum((1, 2)) \
        + (w ** 2 * (edges[:, 1:] - edges[:, :-1])).sum(-1) / 3
    assert float(proposal.distortion_loss(w, edges)) == pytest.approx(float(brute.mean()), rel=1e-5)


def test_box_intersection():
    o = torch.tensor([[0.0, 0.0, 0.0], [-5.0, 0.0, 0.0], [0.0, 5.0, 0.0]])
    d = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    t0, t1 = proposal.box_intersection(o, d, torch.tensor([-1.0, -1, -1]), torch.tensor([2.0, 1, 1]))
    assert torch.allclose(t1[:2], torch.tensor([2.0, 7.0])) and torch.allclose(t0[1], torch.tensor(4.0))
    assert t1[2] < t0[2]  # a miss


# --- accuracy ----------------------------------------------------------------------------------------------------
def per_image_perturbed(scene, gt, angle_deg: float, seed: int = 0):
    """Ground truth where every camera image has its own random rotation error of exactly `angle_deg` (about a
    random axis, through the camera centre): what per-image corrections are for."""
    rng = np.random.default_rng(seed)
    init = gt.copy("per_image_perturbed")
    for cam in scene.cameras():
        ts = scene.frames(cam).timestamps_ns
        T = gt.T_world_from_sensor(cam, ts)
        init.sensor_trajectories[cam] = Trajectory(ts, np.stack([Ti @ se3.random_perturbation(rng, angle_deg, 0.0)
                                                                 for Ti in T]))
    return init


def per_image_errors(scene, pose_set, gt, sub):
    out = {}
    for cam in scene.cameras():
        ts = scene.frames(cam).timestamps_ns
        ts = ts[sub.contains(ts)]
        rot, trans = se3.relative_error(pose_set.T_world_from_sensor(cam, ts), gt.T_world_from_sensor(cam, ts))
        out[cam] = (float(rot.mean()), float(100 * trans.mean()))
    return out


@pytest.mark.slow
def test_per_image_rotation_errors_go_down(scene):
    """Every image 2 deg off (independently): a short run with nerfstudio's pose settings (lr 1e-3, penalties,
    no warm-up) and a small field brings the mean per-image rotation error well below 2 deg on every camera
    (measured: 2.0 -> 0.74 / 1.45 / 1.27 deg) without adding translation error (measured: < 0.25 cm)."""
    gt = scene.pose_set("ground_truth")
    init = per_image_perturbed(scene, gt, 2.0)
    sub = scene.subsequences()[0]
    cfg = build_config(NerfactoOptimizer.Config, {}, [
        "device=cpu", "iterations=160", "camera_rays=512", "sampling.proposal_samples=[24,12]",
        "sampling.camera_samples=12", "field.cell_sizes_m=[1.6,0.4,0.2]", "box.along_m=25", "box.lateral_m=12",
        "box.above_m=14", "execution.log_every=40"])
    result = NerfactoOptimizer(cfg).run(scene, init, [sub], None, NullProgress())
    before, after = per_image_errors(scene, init, gt, sub), per_image_errors(scene, result.pose_set, gt, sub)
    assert all(b[0] == pytest.approx(2.0) for b in before.values())
    mean_after = np.mean([a[0] for a in after.values()])
    assert mean_after < 0.75 * 2.0, after
    assert all(a[0] < 0.9 * 2.0 and a[1] < 2.0 for a in after.values()), after
    log = result.record["subsequences"][sub.id]["log"]
    assert log[-1]["psnr"] > log[0]["psnr"] + 3  # the field did fit


# --- safety ------------------------------------------------------------------------------------------------------
def test_non_finite_loss_is_divergence_and_nothing_is_returned(scene, monkeypatch):
    from drivepose_optimizers.nerfacto import optimizer as module

    real = module.photometric_loss
    monkeypatch.setattr(module, "photometric_loss", lambda a, b: real(a, b) * float("nan"))
    with pytest.raises(OptimizerDivergedError, match="loss became nan"):
        NerfactoOptimizer(config()).run(scene, scene.pose_set("original"), scene.subsequences(), None, NullProgress())


def test_a_non_finite_pose_is_never_returned(scene):
    init = scene.pose_set("original")
    cam = scene.cameras()[0]
    ts = scene.frames(cam).timestamps_ns
    bad = init.T_world_from_sensor(cam, ts[:1])[0].copy()
    bad[0, 3] = np.nan
    with pytest.raises(OptimizerDivergedError, match="not finite"):
        build_pose_set(init, "nerfacto", {cam: ts}, {cam: {0: (1.0, bad)}}, {})


def test_a_runaway_correction_is_divergence(scene):
    with pytest.raises(OptimizerDivergedError, match="pose correction of image"):
        NerfactoOptimizer(config("pose.lr=0.5", "pose.lr_final=0.5", "safety.max_correction_deg=1",
                                 "safety.max_correction_m=0.01")).run(scene, scene.pose_set("original"),
                                                               scene.subsequences()[:1], None, NullProgress())


def test_config_is_validated():
    for bad in ("sampling.proposal_samples=[]", "iterations=0", "pose.warmup=2", "box.lateral_m=0", "device=tpu"):
        with pytest.raises(ConfigError):
            NerfactoOptimizer(config(bad))


# --- checkpoint / resume -----------------------------------------------------------------------------------------
def test_checkpoint_resume_gives_the_same_result(scene, tmp_path, conformance_result):
    init = scene.pose_set("original")
    cfg = config()
    reference = conformance_result.pose_set  # the same config, uninterrupted
    workdir = tmp_path / "interrupted"
    with pytest.raises(_Interrupt):  # stops in the second subsequence (iteration 5..10), after its checkpoint at 5
        NerfactoOptimizer(cfg).run(scene, init, scene.subsequences(), workdir, InterruptingProgress(after=3))
    assert (workdir / "nerfacto_checkpoint.pt").exists()
    resumed = NerfactoOptimizer(cfg).run(scene, init, scene.subsequences(), workdir, NullProgress())
    for cam in scene.cameras():
        np.testing.assert_array_equal(resumed.pose_set.sensor_trajectories[cam].T_world_from_x,
                                      reference.sensor_trajectories[cam].T_world_from_x)
        np.testing.assert_array_equal(resumed.pose_set.extrinsics[cam], reference.extrinsics[cam])
    other = NerfactoOptimizer(dataclasses.replace(cfg, seed=1)).run(scene, init, scene.subsequences()[:1], workdir,
                                                                     NullProgress())
    cam = scene.cameras()[0]
    assert not np.array_equal(other.pose_set.sensor_trajectories[cam].T_world_from_x,
                              reference.sensor_trajectories[cam].T_world_from_x)


def test_cli_writes_and_reads_back_per_frame_poses(tiny_scene, capsys):
    rc = main(["optimize", str(tiny_scene), "--method", "nerfacto", *[a for s in FAST for a in ("--set", s)],
               "--set", "iterations=3", "--subsequences", "000", "--json"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    summary = json.loads(out.out)
    assert summary["pose_set"] == "nerfacto"
    ps = open_scene(tiny_scene).pose_set("nerfacto")
    assert set(ps.sensor_trajectories) == set(open_scene(tiny_scene).cameras())
    assert ps.metadata["method"] == "nerfacto"
    record = json.loads((tiny_scene / "runs" / "nerfacto" / "record.json").read_text())
    assert set(record["record"]["rig_spread"]) == set(ps.sensor_trajectories)
