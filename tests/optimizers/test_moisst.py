"""MOISST optimizer: pose parametrisation, gradient flow between stages and subsequences, checkpoint/resume,
divergence guard, output assembly, and a short end-to-end run on the tiny synthetic scene.

Tests assert behaviour, not speed or benchmark accuracy (benchmarks/accuracy.py measures those).
"""
from __future__ import annotations

import dataclasses
from unittest import mock

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from scene_helpers import FIELD_ONLY_SCHEDULE, InterruptingProgress, configured, tiny_calibration_run  # noqa: E402
from scene_helpers import Interrupt as _Interrupt  # noqa: E402

from drivepose.errors import ConfigError, OptimizerDivergedError  # noqa: E402
from drivepose.format.v1 import open_scene  # noqa: E402
from drivepose.geometry import se3  # noqa: E402
from drivepose.model import Subsequence  # noqa: E402
from drivepose.nerf.pose import ExtrinsicCorrection, TrajectoryCorrection, twist_to_transform  # noqa: E402
from drivepose.progress import NullProgress  # noqa: E402
from drivepose_optimizers.moisst import MoisstOptimizer  # noqa: E402

# Small everything: these tests check wiring, not accuracy.
FAST = dict(calibration__camera_rays=256, calibration__lidar_rays=128, trajectory__camera_rays=128,
            trajectory__lidar_rays=256, sampling__camera_samples=8, sampling__lidar_surface_samples=6,
            sampling__lidar_free_samples=2, field__cell_sizes_m=[1.6, 0.4], field__plane_channels=4, field__hidden=16,
            calibration__iterations=30, trajectory__iterations=10, trajectory__iterations_cold=10,
            execution__checkpoint_every=10, execution__log_every=5, device="cpu",
            execution__subsequence_workers=1,  # stage 2 in this process (test_subsequence_workers_*: the pool)
            **FIELD_ONLY_SCHEDULE)  # these tests are about the field stages


def fast_config(**overrides) -> MoisstOptimizer.Config:
    return configured(MoisstOptimizer.Config, **{**FAST, **overrides})


def halves(scene) -> list[Subsequence]:
    """Two subsequences splitting the tiny scene's trajectory in two (tiny has one subsequence of its own)."""
    t = scene.pose_set("original").trajectory.timestamps_ns
    mid = len(t) // 2
    return [Subsequence("a", int(t[0]), int(t[mid - 1]), 0.0, 0, mid - 1),
            Subsequence("b", int(t[mid]), int(t[-1]), 0.0, mid, len(t) - 1)]


@pytest.fixture(scope="module")
def scene(tiny_scene_master):
    return open_scene(tiny_scene_master)


# --- pose parametrisation ----------------------------------------------------------------------------------
def test_zero_parameters_are_the_identity():
    ext = ExtrinsicCorrection(["cam_a", "cam_b"])
    E = ext.T_sensor_from_corrected(["cam_a", "lidar", "cam_b"])
    assert torch.equal(E, torch.eye(4).expand(3, 4, 4))
    traj = TrajectoryCorrection(np.linspace(-1, 1, 7), n_frequencies=4)
    T = traj.T_rig_from_corrected(torch.linspace(-1.2, 1.2, 11))
    assert torch.equal(T, torch.eye(4).expand(11, 4, 4))


def test_units_scale_the_parameters():
    ext = ExtrinsicCorrection(["cam"], translation_unit_m=0.05, rotation_unit_rad=0.01)
    with torch.no_grad():
        ext.params[0, 0] = torch.tensor([1.0, 0, 0, 0, 0, 2.0])
    T = ext.T_sensor_from_corrected(["cam"])[0].detach().double().numpy()
    assert np.allclose(T[:3, 3], [0.05, 0, 0], atol=1e-7)
    assert np.isclose(se3.rotation_angle_deg(T), np.degrees(0.02), atol=1e-5)


def test_extrinsic_gradient_matches_finite_differences():
    torch.manual_seed(0)
    ext = ExtrinsicCorrection(["cam"]).double()
    with torch.no_grad():
        ext.params.normal_(0, 1.0)
    points = torch.randn(20, 3, dtype=torch.float64) * 5
    target = torch.randn(20, 3, dtype=torch.float64)

    def loss():
        T = ext.T_sensor_from_corrected(["cam"])[0]
        return ((points @ T[:3, :3].T + T[:3, 3] - target) ** 2).sum()

    ext.params.grad = None
    loss().backward()
    analytic = ext.params.grad.clone()
    numeric = torch.zeros_like(analytic)
    h = 1e-6
    for k in range(6):
        with torch.no_grad():
            ext.params[0, 0, k] += h
            up = loss().item()
            ext.params[0, 0, k] -= 2 * h
            down = loss().item()
            ext.params[0, 0, k] += h
        numeric[0, 0, k] = (up - down) / (2 * h)
    assert torch.allclose(analytic, numeric, rtol=1e-5, atol=1e-6)


def test_trajectory_gradient_matches_finite_differences_at_zero():
    torch.manual_seed(0)
    traj = TrajectoryCorrection(np.linspace(-1, 1, 5), n_frequencies=3).double()
    tau = torch.linspace(-1, 1, 9, dtype=torch.float64)
    points = torch.randn(9, 3, dtype=torch.float64)

    def loss():
        T = traj.T_rig_from_corrected(tau)
        return (T[:, :3, :3] @ points[:, :, None])[:, :, 0].sum() + T[:, :3, 3].pow(2).sum() + T[:, 0, 3].sum()

    loss().backward()
    analytic = traj.residuals.grad.clone()
    numeric = torch.zeros_like(analytic)
    h = 1e-6
    for i in range(analytic.shape[0]):
        for k in range(6):
            with torch.no_grad():
                traj.residuals[i, k] += h
                up = loss().item()
                traj.residuals[i, k] -= 2 * h
                down = loss().item()
                traj.residuals[i, k] += h
            numeric[i, k] = (up - down) / (2 * h)
    assert torch.allclose(analytic, numeric, rtol=1e-5, atol=1e-6)
    # the zero-initialised last layer still receives a gradient, so the MLP can leave the identity
    assert traj.mlp[-1].weight.grad.abs().sum() > 0


def test_twist_is_translation_then_rotation_vector():
    twist = torch.tensor([[0.1, 0.2, 0.3, 0.0, 0.0, np.pi / 2]], dtype=torch.float64)
    T = twist_to_transform(twist)[0].detach().numpy()
    assert np.allclose(T[:3, 3], [0.1, 0.2, 0.3])
    assert np.allclose(T[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)


def test_residuals_interpolate_linearly_between_knots():
    traj = TrajectoryCorrection(np.array([-1.0, 0.0, 1.0]), n_frequencies=0, translation_unit_m=1.0)
    with torch.no_grad():
        traj.residuals[:, 0] = torch.tensor([0.0, 1.0, 3.0])
    tw = traj.twists(torch.tensor([-1.0, -0.5, 0.0, 0.5, 1.0]))
    assert torch.allclose(tw[:, 0], torch.tensor([0.0, 0.5, 1.0, 2.0, 3.0]))


# --- gradient flow between subsequences and stages ----------------------------------------------------------
def test_shared_extrinsic_gets_gradient_from_every_subsequence(scene):
    from drivepose.nerf.data import SubsequenceData
    from drivepose.nerf.model import SubsequenceModel

    cfg = fast_config()
    init = scene.pose_set("original")
    ext = ExtrinsicCorrection([c for c in scene.cameras()])
    g = torch.Generator().manual_seed(0)
    for k, sub in enumerate(halves(scene)):
        data = SubsequenceData(scene, init, sub, scene.cameras(), scene.lidars(), torch.device("cpu"))
        model = SubsequenceModel(data, cfg, seed=k)
        ext.params.grad = None
        loss, _ = model.camera_loss(data.sample_pixels(512, g), model.camera_poses(ext), g)
        loss.backward()
        grad = ext.params.grad[0]
        # every camera of this subsequence pushes on its own correction
        assert (grad.abs().sum(-1) > 0).all(), f"subsequence {sub.id}: {grad}"


def test_shared_extrinsic_collects_both_subsequences_in_one_stage(scene):

    captured = {}
    original_step = torch.optim.Adam.step

    def spy(self, *a, **k):
        for group in self.param_groups:
            for p in group["params"]:
                if p.shape[-1] == 6 and p.dim() == 3 and p.grad is not None:
                    captured.setdefault("grads", []).append(p.grad.clone())
        return original_step(self, *a, **k)

    cfg = fast_config(calibration__iterations=12, schedule__pose_warmup=0.0, schedule__trajectory_start=0.0,
                      schedule__pose_ramp=0.0, stage="calibration")
    with mock.patch.object(torch.optim.Adam, "step", spy):
        result = MoisstOptimizer(cfg).run(scene, scene.pose_set("original"), halves(scene), None, NullProgress())
    assert result.record["stages"]["calibration"]["subsequences"] == ["a", "b"]
    assert captured["grads"] and all(g.abs().sum() > 0 for g in captured["grads"])


def test_extrinsic_is_frozen_in_the_trajectory_stage(scene):
    init = scene.pose_set("original")
    cfg = fast_config(stage="trajectory")
    result = MoisstOptimizer(cfg).run(scene, init, scene.subsequences(), None, NullProgress())
    for s in init.extrinsics:
        assert np.array_equal(result.pose_set.extrinsics[s], init.extrinsics[s])
    # the trajectory did move
    moved = np.abs(result.pose_set.trajectory.T_world_from_x - init.trajectory.T_world_from_x).max()
    assert moved > 0
    # and in a full run, stage 2 leaves the stage-1 E_cor untouched
    both = MoisstOptimizer(fast_config(calibration__iterations=20, schedule__pose_warmup=0.2)).run(
        scene, init, scene.subsequences(), None, NullProgress())
    stage2 = [e["twists"] for name, st in both.record["stages"].items() if name.startswith("trajectory:")
              for e in st["log"]]
    stage1_last = both.record["stages"]["calibration"]["log"][-1]["twists"]
    assert stage2 and all(t == stage1_last for t in stage2)


@pytest.mark.parametrize("schedule", [
    dict(),  # joint stage 1 (E_cor trains, shared): here; stage 2 in the workers
    dict(schedule__pose_warmup=1.0),  # E_cor frozen (MOISST's default): stage 1 split, a worker runs both stages
    dict(calibration__per_subsequence=True),  # split too: each worker's E_cor row comes back
], ids=["joint", "split-frozen", "split-per-subsequence"])
def test_subsequence_workers_give_the_same_result_as_one_process(scene, tmp_path, schedule):
    """The per-subsequence stages of two subsequences in two spawned processes = the same run in this process with
    one torch thread (the workers get one each); the parent checkpoints each finished subsequence, so a rerun
    resumes at once."""
    init, subs = scene.pose_set("original"), halves(scene)
    cfg = fast_config(execution__subsequence_workers=2, **schedule)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # what runs here in both: with the workers' one thread, all of it is comparable
    try:
        reference = MoisstOptimizer(fast_config(**schedule)).run(scene, init, subs, None, NullProgress())
        pooled = MoisstOptimizer(cfg).run(scene, init, subs, tmp_path, NullProgress())
    finally:
        torch.set_num_threads(threads)
    split = bool(schedule)
    expected = ([] if split else ["calibration"]) + \
        [n for sub in subs for n in ([f"calibration:{sub.id}"] if split else []) + [f"trajectory:{sub.id}"]]
    assert list(pooled.record["stages"]) == list(reference.record["stages"]) == expected  # in subsequence order
    assert np.array_equal(pooled.pose_set.trajectory.T_world_from_x, reference.pose_set.trajectory.T_world_from_x)
    for s in init.extrinsics:
        assert np.array_equal(pooled.pose_set.extrinsics[s], reference.pose_set.extrinsics[s])
    if schedule.get("calibration__per_subsequence"):
        assert pooled.record["per_subsequence_extrinsics"] == reference.record["per_subsequence_extrinsics"]
        assert pooled.record["per_subsequence_extrinsics"]["a"] != pooled.record["per_subsequence_extrinsics"]["b"]
    for name in expected:  # the workers' records came back: the same losses at the same iterations
        got, want = (r.record["stages"][name]["log"] for r in (pooled, reference))
        assert [(e["iteration"], e["loss"]) for e in got] == [(e["iteration"], e["loss"]) for e in want] and got
    again = MoisstOptimizer(cfg).run(scene, init, subs, tmp_path, NullProgress())  # finished: from the checkpoint
    assert np.array_equal(again.pose_set.trajectory.T_world_from_x, reference.pose_set.trajectory.T_world_from_x)


def test_split_stage_1_keeps_each_subsequences_budget_and_can_be_turned_off(scene):
    """With E_cor frozen in stage 1 each subsequence gets the iterations and the share of the rays it had in the
    joint stage; `calibration.split=false` is the joint stage (one record, both subsequences)."""
    from drivepose.nerf.stages import TwoStageRun

    init, subs = scene.pose_set("original"), halves(scene)
    run = TwoStageRun(fast_config(schedule__pose_warmup=1.0), scene, init, subs, None, NullProgress())
    assert run.split_calibration
    assert run.subsequence_stage_names(subs[0]) == ["calibration:a", "trajectory:a"]
    specs = []
    with mock.patch.object(TwoStageRun, "run_stage", lambda self, spec: specs.append(spec)):
        run.subsequence_stage(subs[0])
    assert specs[0].name == "calibration:a" and specs[0].iterations == 30
    assert (specs[0].camera_rays, specs[0].lidar_rays) == (128, 64)  # 256 / 128 split over the 2 subsequences
    for schedule in (dict(schedule__pose_warmup=1.0, calibration__split=False), dict(schedule__pose_warmup=0.2),
                     dict(schedule__pose_warmup=1.0, calibration__rounds=2,
                          calibration__later_pose_warmup=0.6)):  # E_cor trains: joint
        assert not TwoStageRun(fast_config(**schedule), scene, init, subs, None, NullProgress()).split_calibration
    joint = MoisstOptimizer(fast_config(schedule__pose_warmup=1.0, calibration__split=False, stage="calibration")).run(
        scene, init, subs, None, NullProgress())
    assert list(joint.record["stages"]) == ["calibration"]


def test_split_stage_1_alone_keeps_the_fields_for_a_later_stage_2(scene, tmp_path):
    """`stage=calibration` with the split stage 1: the checkpoint keeps each subsequence's fitted field, here and
    from the workers (as the joint stage does), so stage 2 can warm-start from it; a stage 2 whose field is gone
    starts cold instead of warm-starting an untrained field."""
    from drivepose.nerf.stages import TwoStageRun
    from drivepose_optimizers.moisst.optimizer import MoisstRun

    init, subs = scene.pose_set("original"), halves(scene)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for workers in (1, 2):
            cfg = fast_config(schedule__pose_warmup=1.0, stage="calibration", execution__subsequence_workers=workers)
            MoisstOptimizer(cfg).run(scene, init, subs, tmp_path / f"w{workers}", NullProgress())
    finally:
        torch.set_num_threads(threads)
    saved = [MoisstRun(fast_config(schedule__pose_warmup=1.0, stage="calibration", execution__subsequence_workers=w),
                       scene, init, subs, tmp_path / f"w{w}", NullProgress()) for w in (1, 2)]
    assert all(run.restore() for run in saved)
    here, pooled = saved
    assert (here.state.completed == sorted(pooled.state.completed)
            == ["calibration:a", "calibration:b"])  # pooled: as finished
    assert set(here.state.saved_models) == set(pooled.state.saved_models) == {"a", "b"}
    for sub_id, state in here.state.saved_models.items():
        assert all(torch.equal(t, pooled.state.saved_models[sub_id][n]) for n, t in state.items())
    # stage 2 on that checkpoint : warm (10 iterations), or cold (20)
    specs = []
    with mock.patch.object(TwoStageRun, "run_stage", lambda self, spec: specs.append(spec)):
        here.cfg = fast_config(schedule__pose_warmup=1.0, stage="both", trajectory__iterations_cold=20)
        here.trajectory_stage(subs[0])
        here.state.saved_models.pop("b")  # its field lost
        here.trajectory_stage(subs[1])
    assert [s.iterations for s in specs] == [10, 20]

def test_subsequence_workers_auto_follows_the_torch_threads(scene):
    from drivepose.nerf.stages import TwoStageRun

    init, subs = scene.pose_set("original"), halves(scene)
    threads = torch.get_num_threads()
    try:
        for n_threads, expected in ((1, 1), (2, 2), (4, 2)):  # at most one process per subsequence
            torch.set_num_threads(n_threads)
            run = TwoStageRun(fast_config(execution__subsequence_workers=0), scene, init, subs, None, NullProgress())
            assert run._subsequence_workers(len(subs)) == expected
        assert TwoStageRun(fast_config(execution__subsequence_workers=3), scene, init, subs, None,
                       NullProgress())._subsequence_workers(1) == 1
    finally:
        torch.set_num_threads(threads)


def test_per_subsequence_calibration_outputs_the_median_and_per_frame_camera_poses(scene):
    init = scene.pose_set("original")
    subs = halves(scene)
    cfg = fast_config(calibration__per_subsequence=True, calibration__iterations=20, schedule__pose_warmup=0.0,
                      schedule__trajectory_start=0.0, schedule__pose_ramp=0.0, stage="calibration")
    result = MoisstOptimizer(cfg).run(scene, init, subs, None, NullProgress())
    per_sub = result.record["per_subsequence_extrinsics"]
    assert set(per_sub) == {"a", "b"}
    for cam in scene.cameras():
        a, b = np.asarray(per_sub["a"][cam]), np.asarray(per_sub["b"][cam])
        assert not np.allclose(a, b)  # independent corrections
        median = np.median([a, b], axis=0)
        expected = init.extrinsics[cam] @ se3.from_rotvec_translation(median[3:], median[:3])
        assert np.allclose(result.pose_set.extrinsics[cam], expected, atol=1e-9)
        # frames inside subsequence a are rendered with a's extrinsic
        ts = scene.frames(cam).timestamps_ns
        inside_a = ts[subs[0].contains(ts)]
        T = result.pose_set.T_world_from_sensor(cam, inside_a[:1])[0]
        T_expected = result.pose_set.T_world_from_rig(inside_a[:1], outside="clamp")[0] @ init.extrinsics[cam] @ \
            se3.from_rotvec_translation(a[3:], a[:3])
        assert np.allclose(T, T_expected, atol=1e-6)


# --- checkpoint / resume / determinism ----------------------------------------------------------------------
@pytest.mark.parametrize("rounds,pose_warmup", [(1, 0.2), (2, 0.2), (1, 1.0)])
def test_checkpoint_resume_gives_the_same_result(scene, tmp_path, rounds, pose_warmup):
    init = scene.pose_set("original")
    # rounds = 2: the second round (fresh field) starts at iteration 24, between the checkpoint and the interruption;
    # pose_warmup = 1: stage 1 split, interrupted inside calibration:<id>
    cfg = fast_config(calibration__iterations=30, trajectory__iterations=10, calibration__rounds=rounds,
                      calibration__first_round_fraction=0.8, schedule__pose_warmup=pose_warmup)
    reference = MoisstOptimizer(cfg).run(scene, init, scene.subsequences(), tmp_path / "uninterrupted", NullProgress())
    workdir = tmp_path / "interrupted"
    with pytest.raises(_Interrupt):  # stops at iteration 25 of 30 of stage 1; the checkpoint is at 20
        MoisstOptimizer(cfg).run(scene, init, scene.subsequences(), workdir, InterruptingProgress(after=5))
    assert (workdir / "moisst_checkpoint.pt").exists()
    resumed = MoisstOptimizer(cfg).run(scene, init, scene.subsequences(), workdir, NullProgress())
    assert np.array_equal(resumed.pose_set.trajectory.T_world_from_x, reference.pose_set.trajectory.T_world_from_x)
    for s in init.extrinsics:
        assert np.array_equal(resumed.pose_set.extrinsics[s], reference.pose_set.extrinsics[s])
    # a finished run resumes instantly with the same answer; a changed config does not reuse the checkpoint
    again = MoisstOptimizer(cfg).run(scene, init, scene.subsequences(), workdir, NullProgress())
    assert np.array_equal(again.pose_set.trajectory.T_world_from_x, reference.pose_set.trajectory.T_world_from_x)
    other = MoisstOptimizer(dataclasses.replace(cfg, seed=1)).run(scene, init, scene.subsequences(), workdir,
                                                                   NullProgress())
    assert not np.array_equal(other.pose_set.trajectory.T_world_from_x, reference.pose_set.trajectory.T_world_from_x)


# --- safety -------------------------------------------------------------------------------------------------
def test_divergence_stops_the_run_with_a_clear_error(scene):
    cfg = fast_config(pose__extrinsic_lr=500.0, pose__extrinsic_lr_final=500.0, schedule__pose_warmup=0.0,
                      schedule__pose_ramp=0.0, stage="calibration")
    with pytest.raises(OptimizerDivergedError, match="extrinsic correction"):
        MoisstOptimizer(cfg).run(scene, scene.pose_set("original"), scene.subsequences(), None, NullProgress())


def test_non_finite_loss_is_divergence(scene, monkeypatch):
    from drivepose.nerf import model as model_module

    real = model_module.photometric_loss
    monkeypatch.setattr(model_module, "photometric_loss", lambda a, b: real(a, b) * float("nan"))
    with pytest.raises(OptimizerDivergedError, match="loss became nan"):
        MoisstOptimizer(fast_config(stage="calibration")).run(scene, scene.pose_set("original"),
                                                              scene.subsequences(), None, NullProgress())


def test_config_is_validated():
    with pytest.raises(ConfigError):
        MoisstOptimizer(MoisstOptimizer.Config(stage="everything"))
    with pytest.raises(ConfigError, match="refine.points"):
        MoisstOptimizer(configured(MoisstOptimizer.Config, refine__points=-1))
    for bad in ({"refine__trajectory_lr": -0.1}, {"refine__trajectory_rotation_prior": -1.0},
                {"refine__trajectory_lr": 0.05, "photometric__solver": "lbfgs"}):
        with pytest.raises(ConfigError, match=r"refine\.trajectory"):
            MoisstOptimizer(configured(MoisstOptimizer.Config, **bad))
    if not torch.cuda.is_available():
        from drivepose.nerf.device import resolve_device

        with pytest.raises(ConfigError, match="CUDA"):
            resolve_device("cuda")
        assert resolve_device("auto").type == "cpu"


def test_plugin_is_discoverable():
    from drivepose.plugins import load_plugin

    cls = load_plugin("optimizer", "moisst")
    assert cls is MoisstOptimizer and cls.name == "moisst" and cls.requires == {"torch": "nerf"}


# --- output -------------------------------------------------------------------------------------------------
def test_output_blends_edges_and_keeps_far_poses():
    from drivepose.nerf.output import SubsequenceCorrection, trajectory_twists

    s = 1_000_000_000
    sub = Subsequence("x", 10 * s, 20 * s, 0.0, 0, 0)
    corr = SubsequenceCorrection(sub, 10 * s, 20 * s, lambda tau: np.tile([[0.1, 0, 0, 0, 0, 0.01]], (len(tau), 1)))
    t = np.array([5 * s, 9 * s + s // 2, 10 * s, 15 * s, 20 * s, 20 * s + s // 4, 22 * s])
    tw = trajectory_twists(t, [corr], edge_blend_s=1.0)
    assert np.allclose(tw[[2, 3, 4], 0], 0.1)  # inside
    assert np.isclose(tw[1, 0], 0.05) and np.isclose(tw[5, 0], 0.075)  # fading out at the edges
    assert np.all(tw[[0, 6]] == 0)  # far outside: the initial pose


@pytest.mark.slow
@pytest.mark.xfail(strict=False, reason="open problem: on the 96x64 tiny scene 300 iterations of the field-only "
                   "schedule take the median camera rotation error only from 2.0 to ~1.5-1.9 deg (translation 20 -> "
                   "10-22 cm); see docs/moisst.md")
def test_tiny_run_halves_the_calibration_error(scene):
    """A few hundred iterations on the tiny scene: the extrinsic error must at least halve.

    The field-only schedule (the paper's joint optimisation). MOISST's default halves the rotation in 240 steps of
    stage 0 (test_photometric.py); its translation halves on tiny only with the full budget (20 -> 7.0 cm in 1500
    iterations, 5 min), not with 300 (11.4 cm), so no test here."""
    result, (rot_b, rot_a), (tr_b, tr_a) = tiny_calibration_run(MoisstOptimizer, scene)
    assert rot_a <= 0.5 * rot_b, (rot_b, rot_a)
    assert tr_a <= 0.5 * tr_b, (tr_b, tr_a)
    assert np.isfinite(result.pose_set.trajectory.T_world_from_x).all()
    assert result.record["wall_time_s"] > 0 and result.record["device"] == "cpu"


# --- image-space coarse-to-fine -------------------------------------------------------------------------------
def test_blurred_targets_smooth_the_images_and_blend_between_levels(scene):
    from drivepose.nerf.data import SubsequenceData
    from drivepose.nerf.train import blur_levels

    assert blur_levels(4.0) == [4.0, 2.0, 1.0, 0.5] and blur_levels(0.0) == []
    data = SubsequenceData(scene, scene.pose_set("original"), scene.subsequences()[0], scene.cameras(),
                           scene.lidars(), torch.device("cpu"))
    data.set_blur_levels([1.0, 2.0])
    n, H, W = data.n_images, data.H, data.W
    sharp = data.images.view(n, H, W, 3).float()
    blurred = data.blurred[2.0].view(n, H, W, 3).float()

    def variation(img):
        return (img[:, 1:] - img[:, :-1]).abs().mean() + (img[:, :, 1:] - img[:, :, :-1]).abs().mean()

    assert variation(blurred) < 0.6 * variation(sharp)
    assert abs(float(blurred.mean() - sharp.mean())) < 2.0  # the blur moves no light around on average
    flat = torch.arange(0, n * H * W, 97)
    mid = data._target_rgb(flat, 1.5)
    expected = 0.5 * (data.blurred[1.0][flat].float() + data.blurred[2.0][flat].float()) / 255.0
    assert torch.allclose(mid, expected, atol=1e-6)
    assert torch.equal(data._target_rgb(flat, 0.0), data.images[flat].float() / 255.0)


# --- calibration rounds -----------------------------------------------------------------------------------------
def test_round_bounds_split_the_stage():
    from drivepose.nerf.train import round_bounds

    assert round_bounds(1, 0.4) == [0.0, 1.0]
    assert round_bounds(3, 0.4) == pytest.approx([0.0, 0.4, 0.7, 1.0])


def test_a_new_round_starts_from_a_fresh_field_and_keeps_the_poses(scene):
    from drivepose.nerf.data import SubsequenceData
    from drivepose.nerf.model import SubsequenceModel
    from drivepose.nerf.train import StageRunner, StageSpec

    cfg = fast_config(calibration__rounds=2, calibration__first_round_fraction=0.5, schedule__pose_warmup=0.0,
                      schedule__pose_ramp=0.0)
    data = SubsequenceData(scene, scene.pose_set("original"), scene.subsequences()[0], scene.cameras(),
                           scene.lidars(), torch.device("cpu"))
    model = SubsequenceModel(data, cfg, seed=0)
    ext = ExtrinsicCorrection(scene.cameras())
    spec = StageSpec("calibration", [model], [0], 10, calibrate=True, seed=0, pose_warmup=0.0)
    runner = StageRunner(spec, ext, cfg, torch.device("cpu"))
    spec.iterations = 5  # run the first round only
    runner.run(NullProgress())
    trained = [p.detach().clone() for p in model.field.parameters()]
    poses = ext.params.detach().clone()
    assert poses.abs().sum() > 0
    runner._start_round(1)
    fresh = list(model.field.parameters())
    assert all(not torch.equal(a, b) for a, b in zip(trained, fresh) if a.numel() > 1)
    assert torch.equal(ext.params, poses) and runner.ema_loss is None
    model.reset_field(123)  # deterministic for a seed
    again = [p.detach().clone() for p in model.field.parameters()]
    model.reset_field(123)
    assert all(torch.equal(a, b) for a, b in zip(again, model.field.parameters()))
