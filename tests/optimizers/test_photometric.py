"""Stage 0 / final refinement of the neural-field optimizers: LiDAR-anchored photometric alignment of the camera
extrinsics (drivepose/nerf/photometric.py). Accuracy on the default preset: benchmarks/accuracy.py."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from scene_helpers import SHORT_DEFAULT_SCHEDULE, configured  # noqa: E402

from drivepose.format.v1 import open_scene  # noqa: E402
from drivepose.geometry import se3  # noqa: E402
from drivepose.geometry.camera import CameraModel  # noqa: E402
from drivepose.nerf.photometric import project  # noqa: E402
from drivepose.nerf.result import run_result  # noqa: E402
from drivepose.progress import NullProgress  # noqa: E402
from drivepose_optimizers.moisst import MoisstOptimizer  # noqa: E402


@pytest.fixture(scope="module")
def scene(tiny_scene_master):
    return open_scene(tiny_scene_master)


def test_occupancy_rebuilt_over_moved_points_keeps_box_voxels_and_dilation():
    from drivepose.nerf.occupancy import OccupancyGrid

    # points at voxel centres (no rounding at voxel faces), well inside the box
    cells = np.random.default_rng(1).integers([4, 4, 4], [16, 12, 8], (300, 3))
    points = -1.0 + (cells + 0.5) * 0.25
    grid = OccupancyGrid(points, [-1, -1, -1], [5, 4, 3], voxel_size=0.25, dilation=1)
    moved = grid.rebuilt(points + [0.5, 0.0, 0.0])  # two voxels along x
    assert moved.shape == grid.shape and moved.voxel_size == grid.voxel_size and moved.dilation == 1
    assert torch.equal(moved.bbox_min, grid.bbox_min) and torch.equal(moved.bbox_max, grid.bbox_max)
    assert torch.equal(moved.occupied[2:], grid.occupied[:-2])
    assert not torch.equal(moved.occupied, grid.occupied)


@pytest.mark.parametrize("distortion", [None, {"k1": -0.3, "k2": 0.1, "p1": 0.001, "p2": -0.002, "k3": 0.01}])
def test_projection_matches_the_camera_model(distortion):
    K = np.array([[200.0, 0.5, 61.0], [0.0, 190.0, 40.0], [0.0, 0.0, 1.0]])
    model = CameraModel(120, 80, K, "opencv" if distortion else "pinhole", distortion)
    p = np.random.default_rng(0).uniform([-2, -1.5, 2], [2, 1.5, 9], (50, 3))
    uv_ref, _ = model.project(p)
    coeffs = torch.tensor(model.coeffs, dtype=torch.float64) if model.is_distorted else None
    uv = project(torch.as_tensor(p), torch.as_tensor(K), coeffs).numpy()
    assert np.allclose(uv, uv_ref, atol=1e-9)


def test_mei_projection_matches_the_camera_model_and_is_differentiable():
    K = np.array([[1336.3, 0.0, 716.9], [0.0, 1335.8, 705.8], [0.0, 0.0, 1.0]])
    model = CameraModel(1400, 1400, K, "mei", {"xi": 2.2134, "k1": 0.0168, "k2": 1.6549, "p1": 4e-4, "p2": 4e-4})
    p = np.random.default_rng(0).uniform([-9, -6, 0.2], [9, 6, 9], (50, 3))
    uv_ref, ok = model.project(p)
    assert ok.all()
    pt = torch.as_tensor(p).requires_grad_(True)
    uv = project(pt, torch.as_tensor(K), torch.tensor(model.coeffs, dtype=torch.float64), model.xi)
    assert np.allclose(uv.detach().numpy(), uv_ref, atol=1e-9)
    assert torch.autograd.gradcheck(lambda q: project(q, torch.as_tensor(K), torch.tensor(model.coeffs,
                                    dtype=torch.float64), model.xi), (pt[:5].detach().requires_grad_(True),))


def _errors(scene, pose_set):
    gt = scene.pose_set("ground_truth")
    return np.array([se3.relative_error(pose_set.extrinsics[c], gt.extrinsics[c]) for c in scene.cameras()])


def _run(scene, init, **overrides):
    from drivepose.nerf.stages import TwoStageRun

    cfg = configured(MoisstOptimizer.Config, **{"device": "cpu", "photometric__enabled": True,
                                                "photometric__solver": "adam", "photometric__iterations": 240,
                                                "photometric__blur_px": [4.0, 2.0, 1.0], "photometric__points": 15000,
                                                **overrides})
    run = TwoStageRun(cfg, scene, init, scene.subsequences(), None, NullProgress())
    torch.manual_seed(0)
    run.photometric_stage()
    return run


@pytest.mark.slow
def test_alignment_halves_the_rotation_error_and_moves_only_the_cameras(scene):
    init = scene.pose_set("original")
    run = _run(scene, init)
    result = run_result(run, 1.0)
    before, after = _errors(scene, init), _errors(scene, result.pose_set)
    assert np.median(after[:, 0]) <= 0.5 * np.median(before[:, 0]), (before, after)
    assert (after[:, 0] < before[:, 0]).all()  # every camera's rotation better
    assert np.median(after[:, 1]) < np.median(before[:, 1])
    lidar = init.reference_sensor
    assert np.array_equal(result.pose_set.extrinsics[lidar], init.extrinsics[lidar])
    log = run.state.records["photometric"]["log"]
    assert [lvl["blur_px"] for lvl in log] == [4.0, 2.0, 1.0] and all(lvl["observations"] > 1000 for lvl in log)


def test_final_refinement_runs_after_the_trajectory_stage_and_resumes(scene, tmp_path):
    init = scene.pose_set("original")
    first = MoisstOptimizer(configured(MoisstOptimizer.Config, **SHORT_DEFAULT_SCHEDULE)).run(
        scene, init, scene.subsequences(), tmp_path, NullProgress())
    stages = list(first.record["stages"])
    # E_cor frozen in stage 1 (MOISST's default): split, calibration:<id> then trajectory:<id> per subsequence
    sub = scene.subsequences()[0].id
    assert stages.index("photometric") < stages.index(f"calibration:{sub}") < stages.index(f"trajectory:{sub}") \
        < stages.index("photometric_refine")
    assert all(np.isfinite(T).all() for T in first.pose_set.extrinsics.values())
    # finished: from the checkpoint (a fresh config of the same values)
    again = MoisstOptimizer(configured(MoisstOptimizer.Config, **SHORT_DEFAULT_SCHEDULE)).run(
        scene, init, scene.subsequences(), tmp_path, NullProgress())
    for s in init.extrinsics:
        assert np.array_equal(again.pose_set.extrinsics[s], first.pose_set.extrinsics[s])


def test_refinement_with_a_fixed_trajectory_moves_the_extrinsics_only(scene):
    """`refine.trajectory_lr` 0: the refinement aligns the extrinsics on stage 2's trajectory and keeps it."""
    init = scene.pose_set("original")

    def run(**overrides):
        cfg = configured(MoisstOptimizer.Config, **{**SHORT_DEFAULT_SCHEDULE, "acceptance__enabled": False,
                                                     **overrides})
        return MoisstOptimizer(cfg).run(scene, init, scene.subsequences(), None, NullProgress())

    fixed, without = run(refine__trajectory_lr=0.0), run(refine__enabled=False)
    assert "photometric_refine" in fixed.record["stages"] and "photometric_refine" not in without.record["stages"]
    assert np.array_equal(fixed.pose_set.trajectory.T_world_from_x, without.pose_set.trajectory.T_world_from_x)
    camera = scene.cameras()[0]
    assert not np.array_equal(fixed.pose_set.extrinsics[camera], without.pose_set.extrinsics[camera])


def test_rotation_only_keeps_the_translations_at_the_start(scene):
    from drivepose.nerf.model import occupancy_of
    from drivepose.nerf.photometric import PhotometricProblem, PhotometricSettings, align_extrinsics
    from drivepose.nerf.stages import TwoStageRun

    cfg = MoisstOptimizer.Config(device="cpu")
    run = TwoStageRun(cfg, scene, scene.pose_set("original"), scene.subsequences()[:1], None, NullProgress())
    data = run.data(run.subsequences[0])  # no field: the alignment needs only the data and its occupancy
    settings = PhotometricSettings(iterations=6, blur_px=(2.0,), max_points=3000, rotation_only=True)
    problem = PhotometricProblem(data, occupancy_of(data, cfg), settings, seed=0)
    align_extrinsics([problem], [0], run.extrinsic, run.cameras, settings)
    params = run.extrinsic.params.detach()[0]
    cams = [run.extrinsic.index[c] for c in run.cameras]
    assert torch.count_nonzero(params[cams, :3]) == 0
    assert torch.count_nonzero(params[cams, 3:]) > 0


def test_refinement_with_a_trained_trajectory_pulls_a_displaced_sample_back(scene):
    """From exact poses with one rig sample of T_cor pushed 4 cm sideways, the photometric bundle adjustment
    (trajectory residuals trained with the cameras and scans they move) brings it back; with the trajectory fixed
    (`trajectory_lr` 0) nothing of the trajectory moves."""
    from drivepose.nerf.model import occupancy_of
    from drivepose.nerf.photometric import PhotometricProblem, PhotometricSettings, align_extrinsics
    from drivepose.nerf.pose import TrajectoryCorrection
    from drivepose.nerf.stages import TwoStageRun

    cfg = MoisstOptimizer.Config(device="cpu")
    gt = scene.pose_set("ground_truth")
    run = TwoStageRun(cfg, scene, gt, scene.subsequences()[:1], None, NullProgress())
    data = run.data(run.subsequences[0])
    k = len(data.knot_tau) // 2
    for lr in (0.0, 0.02):
        trajectory = TrajectoryCorrection(data.knot_tau, n_frequencies=0)
        with torch.no_grad():
            trajectory.residuals[k, 1] = 0.04 / trajectory.units[1]  # 4 cm along the rig's y
        start = trajectory.residuals.detach().clone()
        settings = PhotometricSettings(iterations=120, blur_px=(2.0, 1.0), max_points=8000, lr=0.0,
                                       trajectory_lr=lr)
        problem = PhotometricProblem(data, occupancy_of(data, cfg), settings, seed=0, trajectory=trajectory)
        align_extrinsics([problem], [0], run.extrinsic, run.cameras, settings)
        moved = trajectory.residuals.detach()
        if lr == 0.0:
            assert torch.equal(moved, start)
        else:
            offset_m = float(moved[k, 1] * trajectory.units[1])
            assert abs(offset_m) < 0.02, offset_m  # at least halved
            assert torch.isfinite(moved).all()


def test_surface_normals_of_a_noisy_plane_an_edge_and_a_blob():
    from drivepose.nerf.photometric import surface_normals

    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(0, 2, (400, 2)), rng.normal(0, 0.002, 400)]  # z = 0, 2 mm noise
    normals, variation = surface_normals(plane, 16)
    assert np.all(np.abs(normals[:, 2]) > 0.99)
    assert np.all(variation < 0.005)
    # a fold: z = 0 for x < 1, a vertical wall x = 1 above; points at the fold are not planar, far ones are
    wall = np.c_[np.ones(400), rng.uniform(0, 2, 400), rng.uniform(0, 2, 400)]
    pts = np.r_[plane[plane[:, 0] < 1], wall]
    fold_v = surface_normals(pts, 16)[1]
    at_fold = (np.abs(pts[:, 0] - 1) < 0.05) & (pts[:, 2] < 0.05)
    far = (pts[:, 0] < 0.6) | (pts[:, 2] > 0.6)
    assert np.median(fold_v[at_fold]) > 0.05 > np.median(fold_v[far])
    blob_v = surface_normals(rng.normal(0, 1, (500, 3)), 16)[1]
    assert np.median(blob_v) > 0.1
    few_n, few_v = surface_normals(plane[:2], 16)
    assert np.isnan(few_n).all() and np.all(few_v == 0)


def test_edge_on_rays_are_rejected_and_unfitted_normals_pass():
    import torch

    from drivepose.nerf.photometric import not_edge_on

    up = torch.tensor([[0.0, 0.0, 1.0]] * 3 + [[float("nan")] * 3])
    rays = torch.tensor([[1.0, 0.0, -0.2], [1.0, 0.0, -0.01], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    rays = rays / rays.norm(dim=1, keepdim=True)
    assert not_edge_on(rays, up, 0.05).tolist() == [True, False, True, True]
    assert not_edge_on(rays, up, 0.0).all()


def test_a_view_margin_keeps_every_observation_through_a_pose_step(scene):
    """`view_margin_px` > 0: the observations are taken that far inside the images, and a pose step that moves
    some of them past the border keeps them all in the loss; without a margin those leave it."""
    from drivepose.nerf.model import occupancy_of
    from drivepose.nerf.photometric import PhotometricProblem, PhotometricSettings
    from drivepose.nerf.stages import TwoStageRun

    cfg = MoisstOptimizer.Config(device="cpu")
    run = TwoStageRun(cfg, scene, scene.pose_set("ground_truth"), scene.subsequences()[:1], None, NullProgress())
    data = run.data(run.subsequences[0])
    counts = {}
    for margin in (0.0, 8.0):
        settings = PhotometricSettings(blur_px=(1.0,), max_points=3000, view_margin_px=margin)
        problem = PhotometricProblem(data, occupancy_of(data, cfg), settings, seed=0)
        n = problem.update_visibility(run.extrinsic, 0)
        gain, bias = torch.ones(len(run.cameras), 3), torch.zeros(len(run.cameras), 3)
        with torch.no_grad():
            run.extrinsic.params.zero_()
            _, at_start = problem.loss(run.extrinsic, 0, 1.0, gain, bias)
            run.extrinsic.params[0, :, 3:] = 0.05 / cfg.pose.rotation_unit_rad  # 2.9 deg about every axis
            loss, after_step = problem.loss(run.extrinsic, 0, 1.0, gain, bias)
            run.extrinsic.params.zero_()
        assert torch.isfinite(loss)
        counts[margin] = (n, at_start, after_step)
    (n0, start0, step0), (n8, start8, step8) = counts[0.0], counts[8.0]
    assert n8 < n0  # the margin takes fewer observations
    assert start0 == n0 and step0 < n0  # without it, the step drops some
    assert start8 == n8 and step8 == n8  # with it, none


def test_the_atlas_holds_one_pyramid_level_built_like_the_blurred_images(scene):
    """The problem keeps one blur level in memory at a time; each level, built on demand, is every image blurred
    with `blur_images` (dynamic pixels left out) and stacked vertically, whatever level came before."""
    from drivepose.nerf.data import blur_images
    from drivepose.nerf.model import occupancy_of
    from drivepose.nerf.photometric import PhotometricProblem, PhotometricSettings
    from drivepose.nerf.stages import TwoStageRun

    cfg = MoisstOptimizer.Config(device="cpu")
    run = TwoStageRun(cfg, scene, scene.pose_set("ground_truth"), scene.subsequences()[:1], None, NullProgress())
    data = run.data(run.subsequences[0])
    problem = PhotometricProblem(data, occupancy_of(data, cfg), PhotometricSettings(max_points=3000), seed=0)
    n, H, W = data.n_images, data.H, data.W
    images = data.images.view(n, H, W, 3).permute(0, 3, 1, 2).float() / 255.0
    valid = torch.from_numpy(data._valid_canvas.reshape(n, 1, H, W)).float()
    for sigma in (2.0, 0.0, 2.0):
        expected = images if sigma == 0 else blur_images(images, valid, sigma)
        atlas = problem.atlas(sigma)
        assert atlas.shape == (1, 3, n * H, W)
        assert torch.allclose(atlas[0].reshape(3, n, H, W).permute(1, 0, 2, 3), expected, atol=1e-6)
        assert problem.atlas(sigma) is atlas  # held, not rebuilt
