"""SOAC optimizer: conformance, the overlap computation on hand-made rigs, gradient routing (a camera's field learns
from that camera only, the shared E_cor from every subsequence), checkpoint/resume, and a short tiny-preset run.

Tests assert behaviour, not speed or benchmark accuracy (benchmarks/accuracy.py measures those).
"""
from __future__ import annotations

from unittest import mock

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from scene_helpers import (  # noqa: E402
    FIELD_ONLY_SCHEDULE,
    SHORT_DEFAULT_SCHEDULE,
    InterruptingProgress,
    configured,
    tiny_calibration_run,
)
from scene_helpers import Interrupt as _Interrupt  # noqa: E402

from drivepose.format.v1 import open_scene  # noqa: E402
from drivepose.geometry import se3  # noqa: E402
from drivepose.geometry.camera import CameraModel  # noqa: E402
from drivepose.model import Subsequence  # noqa: E402
from drivepose.progress import NullProgress  # noqa: E402
from drivepose.testing import check_optimizer, check_registered  # noqa: E402
from drivepose_optimizers.soac import SoacOptimizer  # noqa: E402

# Small everything: these tests check wiring, not accuracy.
FAST = dict(calibration__camera_rays=256, calibration__lidar_rays=128, trajectory__camera_rays=128,
            trajectory__lidar_rays=256, sampling__camera_samples=8, sampling__lidar_surface_samples=6,
            sampling__lidar_free_samples=2, field__cell_sizes_m=[1.6, 0.4], field__plane_channels=4, field__hidden=16,
            calibration__iterations=20, trajectory__iterations=5, trajectory__iterations_cold=5,
            execution__checkpoint_every=10, execution__log_every=5, device="cpu",
            **FIELD_ONLY_SCHEDULE)  # these tests check SOAC's model (its default schedule: test_default_schedule_*)
# camera axes (x right, y down, z forward) in a frame whose x is forward, z up
R_FORWARD_FROM_CAMERA = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def fast_config(**overrides) -> SoacOptimizer.Config:
    return configured(SoacOptimizer.Config, **{**FAST, **overrides})


@pytest.fixture(scope="module")
def scene(tiny_scene_master):
    return open_scene(tiny_scene_master)


def halves(scene) -> list[Subsequence]:
    t = scene.pose_set("original").trajectory.timestamps_ns
    mid = len(t) // 2
    return [Subsequence("a", int(t[0]), int(t[mid - 1]), 0.0, 0, mid - 1),
            Subsequence("b", int(t[mid]), int(t[-1]), 0.0, mid, len(t) - 1)]


def build_model(scene, sub, config):
    from drivepose.nerf.data import SubsequenceData
    from drivepose_optimizers.soac.model import SoacModel

    init = scene.pose_set("original")
    data = SubsequenceData(scene, init, sub, scene.cameras(), scene.lidars(), torch.device("cpu"))
    torch.manual_seed(0)
    return SoacModel(data, config, seed=0, camera_models=[scene.sensors[c].camera for c in scene.cameras()])


# --- conformance ---------------------------------------------------------------------------------------------
def test_conformance_and_registration(tiny_scene_master):
    check_registered("optimizer", "soac", SoacOptimizer)
    assert SoacOptimizer.requires == {"torch": "nerf"}
    quick = {**FAST, "calibration__iterations": 10, "trajectory__iterations": 3, "schedule__pose_warmup": 0.0,
             "schedule__pose_ramp": 0.0}
    overrides = [f"{k.replace('__', '.')}={v}" for k, v in quick.items() if k != "field__cell_sizes_m"] + \
        ["field.cell_sizes_m=[1.6, 0.4]"]
    result = check_optimizer(SoacOptimizer, tiny_scene_master, overrides=overrides, max_seconds=300)
    record = result.record
    assert record["method"] == "soac" and result.pose_set.name == "soac"
    # stage 1 optimised both subsequences together with one E_cor: every camera moved, the reference did not
    scene = open_scene(tiny_scene_master)
    init = scene.pose_set("original")
    assert record["stages"]["calibration"]["subsequences"] == ["000", "001"]
    for cam in scene.cameras():
        assert not np.array_equal(result.pose_set.extrinsics[cam], init.extrinsics[cam])
    ref = init.reference_sensor
    assert np.array_equal(result.pose_set.extrinsics[ref], init.extrinsics[ref])
    assert set(record["overlap"]) == {"000", "001"}
    cams = scene.cameras()
    for sub, matrix in record["overlap"].items():
        assert set(matrix) == set(cams)
        for cam in cams:
            assert matrix[cam][cam] > 0.9, (sub, cam, matrix)  # a camera sees (almost) all of what it saw
    assert all(r["overlap_rays"] > 0 for r in record["rays"].values())


def test_default_schedule_is_moisst_s():
    """SOAC's defaults are MOISST's for every shared setting (stage 0, refinement with the trajectory, frozen
    extrinsics in stage 1, acceptance test): only the model of a subsequence differs."""
    import dataclasses

    from drivepose_optimizers.moisst import MoisstOptimizer

    moisst, soac = MoisstOptimizer.Config(), SoacOptimizer.Config()
    for f in dataclasses.fields(moisst):
        assert getattr(soac, f.name) == getattr(moisst, f.name), f.name
    assert soac.photometric.enabled and soac.refine.enabled and soac.acceptance.enabled


def test_default_schedule_runs_every_stage_in_order(tiny_scene_master):
    """The default schedule, short: photometric alignment, per subsequence stage 1 then stage 2 (extrinsics frozen
    in stage 1, so split), the refinement, the held-out acceptance test; conformance holds."""
    config = configured(SoacOptimizer.Config, **{**SHORT_DEFAULT_SCHEDULE, "acceptance__points": 3000})
    result = check_optimizer(SoacOptimizer, tiny_scene_master, config=config, max_seconds=300)
    stages = list(result.record["stages"])
    sub = open_scene(tiny_scene_master).subsequences()[0].id
    assert stages.index("photometric") < stages.index(f"calibration:{sub}") < stages.index(f"trajectory:{sub}") \
        < stages.index("photometric_refine") < stages.index("acceptance")
    assert result.record["overlap"]


# --- overlap on hand-made rigs ------------------------------------------------------------------------------
def _ring_occupancy(radius_m=10.0):
    """A closed ring of walls (radius 10 m, 0..4 m high) around the origin: every direction hits a surface."""
    from drivepose.nerf.occupancy import OccupancyGrid

    a = np.linspace(0, 2 * np.pi, 2000, endpoint=False)
    z = np.linspace(-2.0, 4.0, 31)
    A, Z = np.meshgrid(a, z)
    points = np.stack([radius_m * np.cos(A).ravel(), radius_m * np.sin(A).ravel(), Z.ravel()], axis=1)
    floor = np.stack(np.meshgrid(np.linspace(-9, 9, 91), np.linspace(-9, 9, 91)), -1).reshape(-1, 2)
    points = np.concatenate([points, np.c_[floor, np.full(len(floor), -2.0)]])
    return OccupancyGrid(points, [-11.0, -11.0, -3.0], [11.0, 11.0, 5.0], voxel_size=0.2, dilation=1)


def _camera(yaw_deg: float, name: str, position=(0.0, 0.0, 1.0)):
    from drivepose_optimizers.soac.overlap import CameraViews

    K = np.array([[40.0, 0.0, 31.5], [0.0, 40.0, 23.5], [0.0, 0.0, 1.0]])  # 64 x 48, ~77 deg wide
    yaw = np.radians(yaw_deg)
    R_yaw = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    T = se3.make(R_yaw @ R_FORWARD_FROM_CAMERA, position)[None]
    return CameraViews(name, CameraModel(64, 48, K), T)


def test_overlap_of_cameras_facing_away_is_zero_and_of_identical_cameras_full():
    from drivepose_optimizers.soac.overlap import camera_view_points, overlap_fraction, visibility_grid

    occ = _ring_occupancy()
    front, back, twin, side = _camera(0.0, "front"), _camera(180.0, "back"), _camera(0.0, "twin"), _camera(60.0, "side")
    grids = {v.name: visibility_grid(occ, v, stride_px=2, near_m=0.3, far_m=30.0) for v in (front, back, twin, side)}
    points = {v.name: camera_view_points(occ, v, 2, 0.3, 30.0, "cpu") for v in (front, back, twin, side)}
    assert len(points["front"]) > 500
    assert overlap_fraction(grids["back"], points["front"]) == 0.0
    assert overlap_fraction(grids["front"], points["back"]) == 0.0
    assert overlap_fraction(grids["twin"], points["front"]) > 0.97
    assert overlap_fraction(grids["front"], points["front"]) > 0.97
    # 60 deg apart with ~77 deg fields of view: partial overlap, about (77 - 60) / 77 of the view
    partial = overlap_fraction(grids["front"], points["side"])
    assert 0.1 < partial < 0.45, partial


def test_overlap_respects_occlusion():
    """A wall in front of the camera hides the ring behind it: those voxels are not in its visibility grid."""
    from drivepose.nerf.occupancy import OccupancyGrid
    from drivepose_optimizers.soac.overlap import visibility_grid

    ring = _ring_occupancy()
    yz = np.stack(np.meshgrid(np.linspace(-8, 8, 161), np.linspace(-2, 4, 61)), -1).reshape(-1, 2)
    wall = np.c_[np.full(len(yz), 5.0), yz]  # x = 5 m, between the camera and the ring at x = 10 m
    ring_points = ring.occupied.nonzero().numpy() * 0.2 + np.array([-11.0, -11.0, -3.0]) + 0.1
    occ = OccupancyGrid(np.concatenate([ring_points, wall]), [-11.0, -11.0, -3.0], [11.0, 11.0, 5.0], 0.2, 0)
    grid = visibility_grid(occ, _camera(0.0, "front"), stride_px=1, near_m=0.3, far_m=30.0, tolerance_m=0.4)
    behind = torch.tensor([[10.0, 0.0, 1.0], [9.9, 1.0, 0.5]])
    on_wall = torch.tensor([[5.0, 0.0, 1.0], [5.0, 1.0, 0.5]])
    assert not grid.contains(behind).any()
    assert grid.contains(on_wall).all()


# --- gradient routing ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def first_half_model(scene):
    return build_model(scene, halves(scene)[0], fast_config())


def _camera_batch(model, camera: int, n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    batch = model.data.sample_pixels(8 * n, g)
    keep = (batch["sensor"] == camera).nonzero(as_tuple=True)[0][:n]
    return {k: v[keep] for k, v in batch.items()}, g


@pytest.mark.parametrize("fields_train", [False, True])
def test_other_cameras_rays_move_poses_not_the_field(scene, first_half_model, fields_train):
    from drivepose.nerf.pose import ExtrinsicCorrection

    model = first_half_model
    model.fields_train_on_overlap = fields_train  # the ablation must change the outcome, or the test proves nothing
    try:
        cams = model.data.cameras
        ext = ExtrinsicCorrection(cams)
        batch, g = _camera_batch(model, camera=1, n=256)  # cam_front_left only; it overlaps cam_front (field 0)
        model.zero_grad(set_to_none=True)
        loss, info = model.camera_loss(batch, model.camera_poses(ext), g)
        loss.backward()
        assert info["overlap_rays"] > 0
        field0 = model.field[0]
        scene_params = [*field0.grid_parameters(), *field0.geometry_mlp.parameters(), *field0.colour_mlp.parameters()]
        touched = [p.grad is not None and bool(p.grad.abs().sum() > 0) for p in scene_params]
        if fields_train:
            assert any(touched)
        else:
            assert not any(touched), "camera 1's rays changed camera 0's field"
            # ... but camera 1's exposure code inside field 0 learns from them, and camera 0's does not
            app = field0.appearance.weight.grad
            assert app is not None and app[1].abs().sum() > 0 and app[0].abs().sum() == 0
            assert all(p.grad is None or p.grad.abs().sum() == 0 for p in model.sky[0].mlp.parameters())
        # the camera's own field learns from it, and its own E_cor moves; camera 0's E_cor does not
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.field[1].grid_parameters())
        assert ext.params.grad[0, 1].abs().sum() > 0
        assert ext.params.grad[0, 0].abs().sum() == 0
    finally:
        model.fields_train_on_overlap = False


def test_overlap_rays_alone_give_the_extrinsic_a_gradient(first_half_model):
    """With the own-field term switched off the cross renderings still push on the extrinsic: registration."""
    from drivepose.nerf.pose import ExtrinsicCorrection

    model = first_half_model
    ext = ExtrinsicCorrection(model.data.cameras)
    batch, g = _camera_batch(model, camera=1, n=256, seed=1)
    model.zero_grad(set_to_none=True)
    with mock.patch.object(model, "own_weight", 0.0):
        loss, info = model.camera_loss(batch, model.camera_poses(ext), g)
    loss.backward()
    assert info["overlap_rays"] > 0
    assert ext.params.grad[0, 1].abs().sum() > 0
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in model.field[1].grid_parameters())


def test_lidar_supervises_every_field(first_half_model):
    from drivepose.nerf.pose import ExtrinsicCorrection

    model = first_half_model
    g = torch.Generator().manual_seed(0)
    model.zero_grad(set_to_none=True)
    T_lidar = model.lidar_poses(ExtrinsicCorrection(model.data.cameras))
    l_depth, l_los, _ = model.lidar_loss(model.data.sample_lidar(384, g), T_lidar, g, 0.3)
    (l_depth + l_los).backward()
    for c in range(len(model.field)):
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.field[c].grid_parameters()), c
    assert all(len(v) > 0 for v in model.lidar_visible)


def test_shared_extrinsic_gets_gradient_from_every_subsequence(scene):
    from drivepose.nerf.pose import ExtrinsicCorrection

    ext = ExtrinsicCorrection(scene.cameras())
    for sub in halves(scene):
        model = build_model(scene, sub, fast_config())
        g = torch.Generator().manual_seed(0)
        ext.params.grad = None
        loss, _ = model.camera_loss(model.data.sample_pixels(512, g), model.camera_poses(ext), g)
        loss.backward()
        assert (ext.params.grad[0].abs().sum(-1) > 0).all(), f"subsequence {sub.id}: {ext.params.grad}"


# --- checkpoint / resume ------------------------------------------------------------------------------------
def test_checkpoint_resume_gives_the_same_result(scene, tmp_path):
    """The per-camera fields and skies round-trip through the checkpoint (the stage logic is MOISST's, tested
    there across stage boundaries); one subsequence, stage 1 only, to keep it cheap."""
    init = scene.pose_set("original")
    cfg = fast_config(stage="calibration", schedule__pose_warmup=0.1, schedule__pose_ramp=0.0)
    subs = halves(scene)[:1]
    reference = SoacOptimizer(cfg).run(scene, init, subs, tmp_path / "uninterrupted", NullProgress())
    workdir = tmp_path / "interrupted"
    with pytest.raises(_Interrupt):  # stops at iteration 15 of 20 of stage 1; the checkpoint is at 10
        SoacOptimizer(cfg).run(scene, init, subs, workdir, InterruptingProgress(after=3))
    assert (workdir / "soac_checkpoint.pt").exists() and not (workdir / "moisst_checkpoint.pt").exists()
    resumed = SoacOptimizer(cfg).run(scene, init, subs, workdir, NullProgress())
    assert np.array_equal(resumed.pose_set.trajectory.T_world_from_x, reference.pose_set.trajectory.T_world_from_x)
    for s in init.extrinsics:
        assert np.array_equal(resumed.pose_set.extrinsics[s], reference.pose_set.extrinsics[s])
    assert resumed.record["overlap"] == reference.record["overlap"]
    moved = [not np.array_equal(reference.pose_set.extrinsics[c], init.extrinsics[c]) for c in scene.cameras()]
    assert all(moved)  # the comparison is not between two unchanged pose sets


def test_config_is_validated():
    from drivepose.errors import ConfigError

    with pytest.raises(ConfigError, match="overlap.stride_px"):
        SoacOptimizer(configured(SoacOptimizer.Config, overlap__stride_px=0))
    with pytest.raises(ConfigError):
        SoacOptimizer(SoacOptimizer.Config(stage="everything"))


# --- a short real run ---------------------------------------------------------------------------------------
@pytest.mark.slow
def test_tiny_run_improves_the_calibration(scene):
    """The tiny configuration (`TINY_CALIBRATION`: stage 1 alone, 300 iterations, the field-only schedule; median
    rotation 2.00 -> 0.90 deg, translation 20.0 -> 15.2 cm on seed 0) must cut the median rotation error by 30 % and
    not worsen the median translation error. Shorter runs (120 iterations of 512 rays) did not improve reliably."""
    result, (rot_b, rot_a), (tr_b, tr_a) = tiny_calibration_run(SoacOptimizer, scene)
    assert rot_a <= 0.7 * rot_b, (rot_b, rot_a)
    assert tr_a <= 0.95 * tr_b, (tr_b, tr_a)
    assert result.record["wall_time_s"] > 0 and result.record["device"] == "cpu"


def test_ray_counters_of_a_stage_2_worker_add_to_stage_1s(scene):
    """With `subsequence_workers` > 1 a subsequence's stages run on a fresh model in another process: its ray
    counters come back and add to the counts of the stages that ran here (a joint stage 1)."""
    from drivepose_optimizers.soac.optimizer import SoacRun

    run = SoacRun(fast_config(), scene, scene.pose_set("original"), halves(scene), None, NullProgress())
    run.ray_stats["a"] = {"own_rays": 10, "overlap_rays": 2, "calibration__lidar_rays": 5}
    worker = SoacRun(fast_config(), scene, scene.pose_set("original"), halves(scene), None, NullProgress())
    worker.ray_stats["a"] = {"own_rays": 3, "overlap_rays": 1, "calibration__lidar_rays": 4}
    worker.overlaps["b"] = {"cam": {"lidar": 0.5}}  # built only in the worker: its overlap matrix comes back too
    run.absorb_worker_state("a", worker.worker_state("a"))
    assert run.ray_stats["a"] == {"own_rays": 13, "overlap_rays": 3, "calibration__lidar_rays": 9}
    assert worker.worker_state("c") == {"rays": {}, "overlap": None}
    run.absorb_worker_state("b", worker.worker_state("b"))
    assert run.overlaps["b"] == {"cam": {"lidar": 0.5}} and run.ray_stats["b"] == {}
