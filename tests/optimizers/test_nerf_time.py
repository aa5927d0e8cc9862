"""Time offsets in the neural-field optimizers (drivepose/nerf/pose.py): the first-order capture-time model, the
parametrisation net of the mean velocity, the switch, the output pose set and record, and a short stage 0 that
finds an offset the initial pose set gets wrong. Accuracy on the default preset: benchmarks/time_offsets.py."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from drivepose.format.v1 import open_scene  # noqa: E402
from drivepose.geometry import se3, se3_torch  # noqa: E402
from drivepose.nerf.model import occupancy_of  # noqa: E402
from drivepose.nerf.photometric import PhotometricProblem, PhotometricSettings, align_extrinsics  # noqa: E402
from drivepose.nerf.pose import image_rig_poses  # noqa: E402
from drivepose.nerf.result import run_result  # noqa: E402
from drivepose.nerf.stages import TwoStageRun, calibrates_time  # noqa: E402
from drivepose.progress import NullProgress  # noqa: E402
from drivepose_optimizers.moisst import MoisstOptimizer  # noqa: E402


@pytest.fixture(scope="module")
def scene(tiny_scene_master):
    return open_scene(tiny_scene_master)


def _run(scene, init, time_offsets="on") -> TwoStageRun:
    cfg = MoisstOptimizer.Config(device="cpu")
    cfg.pose.time_offsets = time_offsets
    return TwoStageRun(cfg, scene, init, scene.subsequences()[:1], None, NullProgress())


class _Scene:
    """A scene stand-in whose metadata says what `calibrates_time` reads."""

    def __init__(self, metadata):
        self.metadata = metadata


def test_the_switch_follows_the_scenes_promise():
    assert calibrates_time("auto", _Scene({})) is True
    assert calibrates_time("auto", _Scene({"time_synchronised": True})) is False
    assert calibrates_time("on", _Scene({"time_synchronised": True})) is True
    assert calibrates_time("off", _Scene({})) is False


def test_off_keeps_the_state_and_output_of_a_run_without_time(scene):
    run = _run(scene, scene.pose_set("ground_truth"), "off")
    assert run.extrinsic.time_params is None
    assert not any("time" in k for k in run.extrinsic.state_dict())
    result = run_result(run, 1.0)
    assert result.pose_set.time_offsets_ns == {} and result.record["time_offsets"] is None


def test_capture_time_model_is_the_pose_sets_own_to_a_millimetre(scene):
    """The images' rig at a dt correction, with the learnt extrinsic turned physical, is where
    `PoseSet.T_world_from_sensor` puts the camera at t + dt."""
    gt = scene.pose_set("ground_truth")
    run = _run(scene, gt)
    data = run.data(run.subsequences[0])
    dt_ms = 25.0
    with torch.no_grad():
        run.extrinsic.time_params[:] = dt_ms * 1e-3 / run.extrinsic.time_unit_s
        T_local_from_rig = image_rig_poses(data, run.extrinsic, 0).double().numpy()
    physical = gt.copy("physical")  # what the run writes: the offset, and the extrinsic net of it
    for cam in run.cameras:
        physical.time_offsets_ns[cam] = int(dt_ms * 1e6)
        physical.extrinsics[cam] = se3.make(np.eye(3), run.extrinsic.rig_translation_of_time(cam)) @ \
            gt.T_rig_from_sensor(cam)
    worst = 0.0
    for k in range(data.n_images):
        cam = run.cameras[int(data.image_sensor[k])]
        T_model = data.T_world_from_local @ T_local_from_rig[k] @ gt.T_rig_from_sensor(cam)
        T_true = physical.T_world_from_sensor(cam, int(data.image_timestamps_ns[k]))[0]
        worst = max(worst, float(np.linalg.norm(T_model[:3, 3] - T_true[:3, 3])))
    assert worst < 1e-3, worst
    speed = float(np.linalg.norm(run.extrinsic.time_velocity.numpy()))
    assert speed > 2.0  # the tiny drive moves: the check above is not trivially true


def test_a_cameras_pose_is_the_written_pose_sets_at_its_capture_time(scene):
    """With a dt correction and a trajectory correction that changes from knot to knot (the per-sample residuals
    that absorb jitter), the pose the model gives an image is where the written pose set puts that camera:
    T_cor is taken at the capture time t + dt, not at the stamp."""
    gt = scene.pose_set("ground_truth")
    run = _run(scene, gt)
    sub = run.subsequences[0]
    model = run.model(sub)
    data = model.data
    dt_ms = 30.0
    with torch.no_grad():
        run.extrinsic.time_params[:] = dt_ms * 1e-3 / run.extrinsic.time_unit_s
        residuals = model.trajectory.residuals
        residuals[:, 0] = torch.where(torch.arange(len(residuals)) % 2 == 0, 1.0, -1.0)  # +-5 cm, alternating
        residuals[:, 1] = 0.5
        T_model = model.camera_poses(run.extrinsic).double().numpy()
    run.state.final_trajectories[sub.id] = {k: v.detach().clone() for k, v in model.trajectory.state_dict().items()}
    written = run_result(run, 1.0).pose_set
    worst = 0.0
    for k in range(data.n_images):
        cam = run.cameras[int(data.image_sensor[k])]
        t = int(data.image_timestamps_ns[k])
        if not sub.contains(np.array([t + int(dt_ms * 1e6)]))[0]:
            continue
        T_true = written.T_world_from_sensor(cam, t)[0]
        worst = max(worst, float(np.linalg.norm((data.T_world_from_local @ T_model[k])[:3, 3] - T_true[:3, 3])))
    assert worst < 2e-3, worst  # T_cor at the stamp instead: ~3 cm (30 % of the +-5 cm step between knots)


def test_stage_0_moves_a_wrong_time_offset_towards_the_truth_and_reports_it(scene):
    """The initial pose set says every camera fired 20 ms late; the images were taken on time."""
    init = scene.pose_set("ground_truth").copy("late")
    init.time_offsets_ns.update({c: 20_000_000 for c in scene.cameras()})
    run = _run(scene, init)
    cfg = run.cfg
    # a shorter stage 0 than the default (400 iterations, 30 k points, 4 levels): the test's time budget
    cfg.photometric.iterations, cfg.photometric.points, cfg.photometric.blur_px = 160, 8000, [2.0, 1.0]
    data = run.data(run.subsequences[0])
    settings = PhotometricSettings.alignment(cfg)
    problem = PhotometricProblem(data, occupancy_of(data, cfg), settings, seed=0)
    log = align_extrinsics([problem], [0], run.extrinsic, run.cameras, settings)
    corrections = np.array(list(log[-1]["time_corrections_ms"].values()))
    assert np.median(corrections) < -8.0, corrections  # towards -20 ms
    assert all(v is None or v > 0 for v in log[-1]["time_offset_std_ms"].values())
    run.state.finish("photometric", 1.0, log=log)
    result = run_result(run, 1.0)
    record = result.record["time_offsets"]
    for cam in run.cameras:
        assert record[cam]["estimate_ms"] == pytest.approx(20.0 + record[cam]["correction_ms"])
        assert result.pose_set.time_offset_ns(cam) == pytest.approx(record[cam]["estimate_ms"] * 1e6, abs=1)


def test_stage_0_can_leave_the_time_offsets_to_the_later_stages(scene):
    init = scene.pose_set("ground_truth").copy("late")
    init.time_offsets_ns.update({c: 20_000_000 for c in scene.cameras()})
    run = _run(scene, init)
    cfg = run.cfg
    cfg.photometric.calibrate_time = False
    cfg.photometric.iterations, cfg.photometric.points, cfg.photometric.blur_px = 20, 2000, [2.0]
    data = run.data(run.subsequences[0])
    settings = PhotometricSettings.alignment(cfg)
    problem = PhotometricProblem(data, occupancy_of(data, cfg), settings, seed=0)
    log = align_extrinsics([problem], [0], run.extrinsic, run.cameras, settings)
    assert all(v == 0.0 for v in log[-1]["time_corrections_ms"].values())
    assert float(run.extrinsic.params.detach().abs().max()) > 0  # the extrinsics moved


@pytest.fixture(scope="module")
def moving_scene(tmp_path_factory):
    """The tiny scene with a 30 ms rolling shutter and sweeps that are not motion-compensated."""
    from drivepose.config import build_config
    from drivepose_adapters.synthetic import SyntheticAdapter

    config = build_config(SyntheticAdapter.Config, {"preset": "tiny", "seed": 0},
                          ["timing.rolling_shutter_ms=30", "timing.lidar_spin=true"])
    out = tmp_path_factory.mktemp("moving") / "tiny"
    SyntheticAdapter(config).convert(None, None, out, NullProgress())
    return open_scene(out)


def test_sweep_rays_are_placed_at_their_own_time_on_the_current_trajectory(moving_scene):
    """Each LiDAR ray of a raw sweep, placed by the field stages at its own time, lands where
    `temporal.deskew` puts it; placed at its scan's time it would not."""
    run = _run(moving_scene, moving_scene.pose_set("ground_truth"), "off")
    model = run.model(run.subsequences[0])
    data = model.data
    assert data.lidar_time_s is not None and float(data.lidar_time_s.abs().max()) > 0.04
    batch = {"scan": data.lidar_scan, "time_s": data.lidar_time_s}
    with torch.no_grad():
        T_scan = model.lidar_poses(run.extrinsic)
        rays = data.lidar_dirs * data.lidar_ranges[:, None]

        def place(T):
            return ((T[:, :3, :3] @ rays[:, :, None])[:, :, 0] + T[:, :3, 3]).double().numpy()

        at_own_time = place(model.lidar_ray_poses(T_scan, batch))
        at_scan_time = place(T_scan[data.lidar_scan])
    deskewed = data.points_local  # temporal.deskew on the initial (here: true) trajectory
    assert np.abs(at_own_time - deskewed).max() < 2e-3
    assert np.percentile(np.linalg.norm(at_scan_time - deskewed, axis=1), 90) > 0.03


def test_a_rolling_shutter_point_is_seen_with_the_pose_of_its_line(moving_scene):
    """Projected by stage 0, a LiDAR point falls on the line whose time's pose projects it there (to a twentieth
    of a pixel); the image's middle-line pose alone misses it by up to tenths of a pixel."""
    from drivepose.nerf.pose import motion_within_frame

    gt = moving_scene.pose_set("ground_truth")
    run = _run(moving_scene, gt, "off")
    data = run.data(run.subsequences[0])
    assert data.rolling_shutter
    problem = PhotometricProblem(data, occupancy_of(data, run.cfg), PhotometricSettings(max_points=2000), seed=0)
    T = problem.camera_poses(run.extrinsic, 0)
    k = data.n_images // 2
    point = torch.arange(len(problem.points))
    image = torch.full_like(point, k)
    with torch.no_grad():
        uv, _, inside = problem._project_pairs(T, point, image)
        naive, _, _ = problem._project_with(se3_torch.inverse(T)[image], problem.points[point], image, 0.0)
        line_s = data.line_times_s(data.image_sensor[image], uv[:, 0], uv[:, 1])
        T_line = motion_within_frame(data, None, data.image_time_s[image], line_s) @ T[image]
        again, _, _ = problem._project_with(se3_torch.inverse(T_line), problem.points[point], image, 0.0)
    m = inside
    assert int(m.sum()) > 100
    assert float((again[m] - uv[m]).norm(dim=1).max()) < 0.05
    assert float((naive[m] - uv[m]).norm(dim=1).max()) > 0.3  # far-off lines of a near point: tenths of a pixel


def test_the_motion_interpolated_per_frame_is_the_trajectorys_own(moving_scene):
    """`line_motion` and `point_motion` evaluate the corrected rig once per frame, at knots over the readout or
    the spin and at the trajectory samples inside it: on a jittered trajectory whose correction has rough
    per-sample residuals and a non-zero MLP, a line's and a sweep point's motion match `motion_within_frame`'s
    per-observation one to a quarter of a millimetre and a thousandth of a degree and more; `apply` and `undo`
    are the motion and its inverse applied to points."""
    from drivepose.nerf.pose import TrajectoryCorrection, line_motion, motion_within_frame, point_motion

    run = _run(moving_scene, moving_scene.pose_set("original"), "off")
    data = run.data(run.subsequences[0])
    p = run.cfg.pose
    trajectory = TrajectoryCorrection(data.knot_tau, p.trajectory_frequencies, p.trajectory_hidden,
                                      p.trajectory_layers, p.translation_unit_m, p.trajectory_rotation_unit_rad)
    g = torch.Generator().manual_seed(0)
    n = 5000
    with torch.no_grad():
        trajectory.residuals.copy_(torch.randn(trajectory.residuals.shape, generator=g) * 0.4)  # ~2 cm, 0.1 deg
        last = trajectory.mlp[-1]
        last.weight.copy_(torch.randn(last.weight.shape, generator=g) * 0.3)  # a smooth correction of centimetres
        image = torch.randint(data.n_images, (n,), generator=g)
        line_s = (torch.rand(n, generator=g) * 2 - 1) * data.half_readout_s(data.image_sensor[image])
        ray = torch.randint(len(data.lidar_scan), (n,), generator=g)
        scan, ray_s = data.lidar_scan[ray], data.lidar_time_s[ray]
        cases = [(line_motion(data, trajectory, data.image_time_s, image), line_s, data.image_time_s[image]),
                 (point_motion(data, trajectory, scan), ray_s, data.scan_time_s[scan])]
        points = torch.randn(n, 3, generator=g) * 10.0
        for motion, within_s, frame_time_s in cases:
            interpolated = motion.at(within_s)
            exact = motion_within_frame(data, trajectory, frame_time_s, within_s)
            assert float(exact[:, :3, 3].norm(dim=1).median()) > 0.02  # the lines and rays do move: centimetres
            assert float((interpolated[:, :3, 3] - exact[:, :3, 3]).norm(dim=1).max()) < 2.5e-4
            angle = se3_torch.so3_log(interpolated[:, :3, :3].transpose(1, 2) @ exact[:, :3, :3]).norm(dim=1)
            assert float(angle.max()) < np.deg2rad(2e-3)
            moved = (interpolated[:, :3, :3] @ points[:, :, None])[:, :, 0] + interpolated[:, :3, 3]
            assert float((motion.apply(within_s, points) - moved).norm(dim=1).max()) < 1e-4
            assert float((motion.undo(within_s, moved) - points).norm(dim=1).max()) < 1e-4
