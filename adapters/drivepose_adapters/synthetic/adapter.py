"""`SyntheticAdapter.convert`: generate a street, drive through it, render the sensors, write the scene."""
from __future__ import annotations

import dataclasses
import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from drivepose import temporal
from drivepose.errors import DriveposeError
from drivepose.format.v1 import SceneWriter
from drivepose.geometry import se3
from drivepose.model import PoseSet, Trajectory
from drivepose.progress import Progress

from . import render, rig, shading, timing, traffic, world
from .config import SYNCHRONISED_DATASETS, Config, resolve, scene_name
from .rigs import RigSpec
from .road import EgoPath, Road, SpeedProfile

EPOCH_NS = 1_600_000_000_123_456_000  # first sweep (2020-09-13), an ordinary int64 ns timestamp
ROAD_MARGIN_M = 40.0  # street built beyond both ends of the drive
MESH_PATH = "synthetic/mesh.ply"
PERTURBATION_PATH = "synthetic/perturbation.npz"
BOXES_EXACT_PATH = "synthetic/boxes_exact.npz"

# Independent random streams: changing one part of the config leaves the others' draws unchanged.
STREAMS = dict(road=1, street=2, drive=3, rig=4, timing=5, extrinsic_error=6, trajectory_error=7, traffic=8,
               shading=9, lidar_noise=10, lidar_dropouts=11, exposure=12, sensor_noise=13, box_errors=14,
               pedestrians=15, camera_time_offsets=16)


def _rng(seed: int, stream: str, *more: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), STREAMS[stream], *more])


def _subsequences(pose_set: PoseSet, lidar_ns: np.ndarray, length_m: float):
    """Pieces of `length_m` metres of the reference sensor's path (the last, partial piece is dropped)."""
    try:
        from drivepose.subsequences import frames_trajectory, split_by_distance
    except ImportError:
        return None
    return split_by_distance(frames_trajectory(pose_set, lidar_ns), length_m, first_index=0, overlap_m=0.0)


def _dynamic_module():
    try:
        from drivepose import dynamic
    except ImportError:
        raise DriveposeError("moving objects are not available yet (drivepose.dynamic is missing)",
                             "synthetic config: moving_objects", "set moving_objects=0") from None
    return dynamic


def _ordered_map(fn, items, threads: int):
    """`map(fn, items)` computed `threads` at a time (results in order, a bounded look-ahead); pending work is
    cancelled when the consumer stops early or an item fails, so an interrupt does not wait for the rest."""
    items = list(items)
    if threads <= 1:
        yield from map(fn, items)
        return
    ex = ThreadPoolExecutor(threads, thread_name_prefix="synthetic")
    try:
        pending = [ex.submit(fn, x) for x in items[: 2 * threads]]
        nxt = len(pending)
        while pending:
            result = pending.pop(0).result()
            if nxt < len(items):
                pending.append(ex.submit(fn, items[nxt]))
                nxt += 1
            yield result
    finally:
        ex.shutdown(wait=True, cancel_futures=True)


@dataclasses.dataclass
class SceneModel:
    """Everything generated before rendering (also handy in tests and notebooks)."""

    config: Config
    rig: RigSpec
    road: Road
    table: world.ObjectTable
    geometry: world.Geometry
    layout: world.StreetLayout
    sensors: list
    lidar_ns: np.ndarray
    camera_ns: dict
    ground_truth: PoseSet
    original: PoseSet
    extrinsic_deltas: dict
    trajectory_perturbation: rig.TrajectoryPerturbation
    moving: list  # traffic.MovingObject: the moving cars, then the pedestrians
    boxes: object  # as annotated: what the scene records and what masks and point removal use
    shader: shading.Shader
    boxes_exact: object  # the true boxes (the same object when realism.box_errors is off)


def build(config: Config) -> SceneModel:
    """Generate the street, the drive, the rig and both pose sets (no rendering)."""
    c = config
    road = Road(_rng(c.seed, "road"), -ROAD_MARGIN_M, c.length_m + ROAD_MARGIN_M)
    table = world.ObjectTable()
    geometry, layout = world.build_street(_rng(c.seed, "street"), road, table, c.length_m)

    # the drive: sweeps at rate_hz, arc length from a speed profile, poses from the road geometry
    n = c.frames
    lidar_ns = EPOCH_NS + np.round(np.arange(n) * (1e9 / c.rate_hz)).astype(np.int64)
    drive_rng = _rng(c.seed, "drive")
    speed = SpeedProfile(drive_rng, c.length_m)
    ego = EgoPath(drive_rng)
    ego_s = speed(np.arange(n) / (n - 1))
    gt_trajectory = Trajectory(lidar_ns, ego.T_world_from_rig(road, ego_s), "ground_truth trajectory")

    spec = rig.rig_spec(c)
    lidar_name = spec.lidar.name
    rig_rng = _rng(c.seed, "rig")
    sensors = rig.sensors(spec, c, rig_rng)
    gt_extrinsics = rig.ground_truth_extrinsics(spec, rig_rng)
    camera_ns = rig.camera_timestamps(lidar_ns, spec, _rng(c.seed, "timing"))

    err_rng = _rng(c.seed, "extrinsic_error")
    deltas = {}
    orig_extrinsics = {lidar_name: gt_extrinsics[lidar_name].copy()}
    for s in sensors:
        if s.name == lidar_name:
            continue
        delta = se3.random_perturbation(err_rng, c.extrinsic_rotation_deg, c.extrinsic_translation_m)
        deltas[s.name] = delta
        orig_extrinsics[s.name] = gt_extrinsics[s.name] @ delta
    perturbation = rig.trajectory_perturbation(lidar_ns, c, _rng(c.seed, "trajectory_error"))
    time_offsets = timing.camera_time_offsets_ns(_rng(c.seed, "camera_time_offsets"),
                                                 [s.name for s in sensors if s.kind == "camera"],
                                                 c.timing.camera_time_offset_ms)
    ground_truth = PoseSet("ground_truth", lidar_name, gt_extrinsics, gt_trajectory,
                           metadata={"source": "synthetic ground truth (exact)"}, time_offsets_ns=time_offsets)
    original = PoseSet("original", lidar_name, orig_extrinsics, perturbation.apply(gt_trajectory),
                       metadata={"source": "synthetic ground truth perturbed, see scene metadata 'synthetic'"})

    moving = traffic.moving_cars(_rng(c.seed, "traffic"), road, table, c.moving_objects, lidar_ns, ego_s,
                                 first_id=len(layout.parked))
    if c.pedestrians:
        moving += traffic.pedestrians(_rng(c.seed, "pedestrians"), road, table, c.pedestrians, lidar_ns, ego_s,
                                      layout.crosswalks, first_id=len(layout.parked) + len(moving))
    boxes_exact = traffic.boxes(layout.parked, moving, lidar_ns)
    boxes = traffic.annotated(boxes_exact, _rng(c.seed, "box_errors")) if c.realism.box_errors else boxes_exact
    kinds, colours, params = table.arrays()
    shader = shading.Shader(_rng(c.seed, "shading"), kinds, colours, params, layout.crosswalks, road.theta0,
                            specular=c.realism.specular)
    return SceneModel(c, spec, road, table, geometry, layout, sensors, lidar_ns, camera_ns, ground_truth, original,
                      deltas, perturbation, moving, boxes, shader, boxes_exact)


def _export_mesh(path: Path, geometry: world.Geometry) -> int:
    import trimesh

    V, F, _, _ = geometry.arrays()
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh = trimesh.Trimesh(vertices=V, faces=F, process=False)
    path.write_bytes(trimesh.exchange.ply.export_ply(mesh, encoding="binary", include_attributes=False))
    return len(F)


def promises_synchronisation(c: Config) -> bool:
    """Whether the scene's metadata promises synchronised timestamps (`time_synchronised`), so that the optimizers'
    `pose.time_offsets` auto leaves time out (drivepose/nerf/stages.py). The generator knows whether its clocks
    agree: a scene without camera time offsets promises it where its dataset's adapter would (the generic presets;
    the dataset-shaped ones of `SYNCHRONISED_DATASETS`), so a rehearsal runs what a user of that data gets."""
    return not c.timing.camera_time_offset_ms and (c.dataset is None or c.dataset in SYNCHRONISED_DATASETS)


def _metadata(model: SceneModel, mesh_triangles: int | None) -> dict:
    from . import sensor_effects

    c = model.config
    extrinsics = {}
    for name, delta in model.extrinsic_deltas.items():
        rot, trans = se3.relative_error(delta, np.eye(4))
        extrinsics[name] = {"T_delta": delta.tolist(), "rotation_deg": float(rot), "translation_m": float(trans)}
    p = model.trajectory_perturbation
    config = {k: v for k, v in dataclasses.asdict(c).items() if k != "threads"}  # threads change nothing
    if not c.timing.enabled:  # written only with a switch on: a scene without time effects keeps its scene.json
        del config["timing"]
    meta = {
        "generator": "drivepose_adapters.synthetic",
        "seed": int(c.seed),
        "preset": c.preset,
        "config": config,
        "perturbation": {
            "convention": "T_rig_from_sensor[original] = T_rig_from_sensor[ground_truth] @ T_delta; "
                          "T_world_from_rig[original] = (R_drift R, t + drift + jitter), world frame",
            "reference_sensor": model.rig.lidar.name,
            "extrinsics": extrinsics,
            "trajectory": {
                "drift_max_m": float(np.linalg.norm(p.drift_m, axis=1).max()),
                "rotation_drift_max_deg": float(np.degrees(np.linalg.norm(p.rotation_drift_rotvec, axis=1).max())),
                "jitter_sigma_m": float(c.trajectory_jitter_m),
                "jitter_rms_m": float(np.sqrt((p.jitter_m ** 2).sum(1).mean())),
                "se2_poses": bool(p.se2),
                "per_frame": PERTURBATION_PATH,
            },
        },
        "mesh": {"path": MESH_PATH, "frame": "world", "triangles": mesh_triangles} if mesh_triangles else None,
        "rig": model.rig.dataset or "generic",
        "camera_trigger": model.rig.trigger,
        "camera_time_offsets_ns": rig.trigger_offsets_ns(model.rig),
        "camera_time_jitter_ns": rig.CAMERA_JITTER_NS,
        "keyframes": rig.keyframes(model.lidar_ns, model.camera_ns, model.rig),
        "sun_direction_world": model.shader.sun.tolist(),
        "moving_objects": sum(obj.category == "car" for obj in model.moving),
        "pedestrians": sum(obj.category == "pedestrian" for obj in model.moving),
        "parked_cars": len(model.layout.parked),
        "crosswalks_s_m": model.layout.crosswalks.tolist(),
        "realism": dataclasses.asdict(c.realism),
        "sensor_effects": sensor_effects.describe(c.realism),
        "box_errors": _box_error_metadata(model),
    }
    if c.timing.enabled:
        meta["timing"] = timing.describe(c.timing, model.sensors, model.ground_truth)
    return meta


def _box_error_metadata(model: SceneModel) -> dict | None:
    """The annotation-error model and its realised size, or None when the boxes are exact."""
    if not model.config.realism.box_errors:
        return None
    exact, annotated = model.boxes_exact, model.boxes
    centre_error = np.linalg.norm(annotated.T_world_from_box[:, :3, 3] - exact.T_world_from_box[:, :3, 3], axis=1)
    return {
        "exact_boxes": BOXES_EXACT_PATH,
        "centre_offset_m": list(traffic.BOX_CENTRE_OFFSET_M),
        "size_error_fraction": list(traffic.BOX_SIZE_ERROR),
        "heading_error_deg": list(traffic.BOX_HEADING_ERROR_DEG),
        "jitter_sigma_m": list(traffic.BOX_JITTER_M),
        "heading_jitter_sigma_deg": traffic.BOX_HEADING_JITTER_DEG,
        "centre_error_rms_m": float(np.sqrt((centre_error ** 2).mean())) if len(centre_error) else 0.0,
    }


class SyntheticAdapter:
    """Procedural street scenes with exact ground truth: the embedded default dataset of drivepose."""

    name = "synthetic"
    Config = Config

    def __init__(self, config: Config | None = None):
        self.config = config if config is not None else Config()

    def scenes(self, source: Path | None = None) -> list[str]:
        return [scene_name(resolve(self.config))]

    def convert(self, source: Path | None, scene: str | None, out: Path, progress: Progress) -> Path:
        """Build the street and the drive, render the LiDAR sweeps and the camera images, write the scene."""
        c = resolve(self.config)
        name = scene_name(c)
        if scene is not None and scene != name:
            raise DriveposeError(f"the synthetic adapter makes one scene, {name!r}, not {scene!r}", "convert synthetic",
                                 "leave the scene out, or choose the preset and seed with --set")
        out = Path(out)
        if out.exists():
            raise DriveposeError("output already exists", str(out), "choose another output (the CLI has --overwrite)")
        dynamic = _dynamic_module() if c.moving_objects or c.pedestrians else None
        threads = c.threads or min(4, os.cpu_count() or 1)
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        with progress.task("building street", total=None):
            model = build(c)
            renderer = _renderer(model)
        timings["build"] = time.perf_counter() - t0
        source = {"adapter": "synthetic", "preset": c.preset, "seed": int(c.seed)}
        if c.dataset is not None:  # the dataset this drive is shaped like (per-dataset defaults, e.g. downscale)
            source.update(dataset=c.dataset, image_scale=float(c.image_scale) if c.width is None else None)
        with SceneWriter(out, name=name, reference_sensor=model.rig.lidar.name, source=source) as w:
            for s in model.sensors:
                w.add_sensor(s, model.lidar_ns if s.kind == "lidar" else model.camera_ns[s.name])
            w.add_pose_set(model.ground_truth)
            w.add_pose_set(model.original)
            t1 = time.perf_counter()
            _write_lidar_sweeps(w, model, renderer, dynamic, threads, progress)
            timings["lidar"] = time.perf_counter() - t1
            t2 = time.perf_counter()
            _write_camera_images(w, model, renderer, dynamic, threads, progress)
            timings["cameras"] = time.perf_counter() - t2
            _write_ground_truth_extras(w, model)
        timings["total"] = time.perf_counter() - t0
        progress.log("synthetic: " + ", ".join(f"{k} {v:.1f} s" for k, v in timings.items()))
        return out


def _renderer(model: SceneModel) -> render.Renderer:
    """The ray caster of the static street with its shading."""
    V, F, L, O = model.geometry.arrays()
    static = render.MeshScene(V, F, L, O)
    kinds, colours, params = model.table.arrays()
    return render.Renderer(static, model.shader.extend(kinds, colours, params), shadows=model.config.shadows)


def _write_lidar_sweeps(w: SceneWriter, model: SceneModel, renderer: render.Renderer, dynamic, threads: int,
                        progress: Progress) -> None:
    """Render and write every LiDAR sweep at the ground-truth poses, each firing at its own time in a sweep that
    is not motion-compensated (moving objects' points removed if asked)."""
    c, gt = model.config, model.ground_truth
    lidar = model.rig.lidar
    sensor = next(s for s in model.sensors if s.name == lidar.name)
    directions = render.lidar_directions(lidar.beams, lidar.azimuth_steps, lidar.min_elevation_deg,
                                         lidar.max_elevation_deg)
    capture = timing.Capture.of_lidar(sensor, directions)
    T_lidar = capture.poses(gt, lidar.name, model.lidar_ns)  # (sweeps, firing times, 4, 4)
    time_column = temporal.POINT_TIME_COLUMN in sensor.point_columns

    def sweep(i: int) -> np.ndarray:
        slice_ns = capture.slice_ns(gt, lidar.name, int(model.lidar_ns[i]))
        T, moving, time_of_ray = capture.renderer_args(T_lidar[i], _moving_scenes(model, slice_ns))
        pts, rays = renderer.lidar_returns(directions, T, lidar.max_range_m, moving, lidar.range_noise_m,
                                           _rng(c.seed, "lidar_noise", i),
                                           _rng(c.seed, "lidar_dropouts", i) if c.realism.lidar_dropouts else None,
                                           time_of_ray)
        if c.remove_dynamic_points and model.moving:
            keep = _outside_moving_boxes(dynamic, model, pts, capture.time_of(rays), capture, T_lidar[i], slice_ns)
            pts, rays = pts[keep], rays[keep]
        return np.concatenate([pts, timing.point_times_s(capture, rays)], axis=1) if time_column else pts

    with progress.task("rendering LiDAR", total=len(model.lidar_ns)) as task:
        for i, pts in enumerate(_ordered_map(sweep, range(len(model.lidar_ns)), threads)):
            w.write_points(lidar.name, i, pts)
            task.advance(1)


def _moving_scenes(model: SceneModel, slice_ns: np.ndarray) -> list:
    """The moving objects' scene at each of the times (None each without moving objects)."""
    return traffic.scenes_at(model.moving, model.lidar_ns, slice_ns)


def _outside_moving_boxes(dynamic, model: SceneModel, points: np.ndarray, time_of_point: np.ndarray,
                          capture: timing.Capture, T_world_from_lidar: np.ndarray, slice_ns: np.ndarray) -> np.ndarray:
    """(N,) bool: the points outside every enlarged moving box, each point placed in the world from the pose of
    its firing time and tested against the boxes of that time's slice (`dynamic.filter_scan` per firing)."""
    world = np.empty((len(points), 3))
    for k, rows in render.index_groups(time_of_point):
        world[rows] = se3.transform_points(T_world_from_lidar[k], points[rows, :3].astype(np.float64))
    keep = np.ones(len(points), bool)
    boxes = dynamic.boxes_at_times(model.boxes, slice_ns)
    for s, rows in render.index_groups(capture.slice_of_time[time_of_point]):
        if len(boxes[s]):
            keep[rows] = dynamic.points_outside_boxes(world[rows], boxes[s], model.config.dynamic_mask_margin_m)
    return keep


def _write_camera_images(w: SceneWriter, model: SceneModel, renderer: render.Renderer, dynamic, threads: int,
                         progress: Progress) -> None:
    """Render and write every camera image at the ground-truth poses (each line at its own time with a rolling
    shutter), with its dynamic mask when cars move and the camera effects of `realism` (`sensor_effects`)."""
    from . import sensor_effects

    c, gt = model.config, model.ground_truth
    cameras = {s.name: (s.camera, render.CameraRays.of(s.camera, c.supersample),
                        gt.T_world_from_sensor(s.name, model.camera_ns[s.name]))
               for s in model.sensors if s.kind == "camera"}
    captures = {s.name: timing.Capture.of_camera(s) for s in model.sensors if s.kind == "camera"}
    T_lines = {name: captures[name].poses(gt, name, model.camera_ns[name]) for name in cameras}
    windows = {name: timing.line_windows(captures[name], cam.width, cam.height)
               for name, (cam, _, _) in cameras.items()}
    jobs = [(name, i) for name in cameras for i in range(len(model.camera_ns[name]))]
    start_ns, end_ns = int(model.lidar_ns[0]), int(model.lidar_ns[-1])
    index = {name: k for k, name in enumerate(cameras)}  # the camera's place in the rig: its random streams
    effects = {name: sensor_effects.camera_effects(c.realism, cam, rays.centre, _rng(c.seed, "exposure", index[name]),
                                                   start_ns, end_ns, rays.has_ray)
               for name, (cam, rays, _) in cameras.items()}
    shutter = {name: gt.T_world_from_sensor(name, sensor_effects.shutter_times_ns(
        model.camera_ns[name], c.realism.exposure_time_ms, start_ns, end_ns).ravel()).reshape(-1, 2, 4, 4)
        for name in cameras if effects[name].motion_blur}

    def image(job: tuple[str, int]) -> tuple[np.ndarray, np.ndarray | None]:
        name, i = job
        cam, rays, T_cam = cameras[name]
        t_ns = int(model.camera_ns[name][i])
        slice_ns = captures[name].slice_ns(gt, name, t_ns)
        T, moving, time_of_pixel = captures[name].renderer_args(T_lines[name][i], _moving_scenes(model, slice_ns))
        fx = effects[name]
        if fx.any:
            linear, depth = renderer.render_camera(rays, T, moving, c.adaptive_supersampling, linear=True,
                                                   time_of_pixel=time_of_pixel)
            noise_rng = _rng(c.seed, "sensor_noise", index[name], i) if fx.noise else None
            # the effects take the frame's own pose (its middle line's), motion blur's flow too
            rgb = sensor_effects.quantise(fx.apply(linear, depth, t_ns, T_cam[i],
                                                   tuple(shutter[name][i]) if fx.motion_blur else None, noise_rng))
        else:
            rgb = renderer.render_camera(rays, T, moving, c.adaptive_supersampling, time_of_pixel=time_of_pixel)
        mask = None
        if model.moving:
            mask = _camera_mask(dynamic, model, cam, T_lines[name][i], captures[name], windows[name], slice_ns)
        return rgb, mask

    with progress.task("rendering cameras", total=len(jobs)) as task:
        for (name, i), (rgb, mask) in zip(jobs, _ordered_map(image, jobs, threads)):
            w.write_image(name, i, rgb)
            if mask is not None:
                w.write_mask(name, i, mask)
            task.advance(1)


def _camera_mask(dynamic, model: SceneModel, camera, T_world_from_camera: np.ndarray, capture: timing.Capture,
                 windows: list, slice_ns: np.ndarray) -> np.ndarray:
    """(H, W) bool dynamic mask of one image: the pixels of each capture time (a rolling shutter's line, or the
    whole image) masked from that time's pose by the boxes of its slice."""
    boxes = dynamic.boxes_at_times(model.boxes, slice_ns)
    mask = np.zeros((camera.height, camera.width), bool)
    for k, (rows, columns) in enumerate(windows):
        mask[rows, columns] = dynamic.camera_mask(timing.window_camera(camera, rows, columns), T_world_from_camera[k],
                                                  boxes[capture.slice_of_time[k]], model.config.dynamic_mask_margin_m)
    return mask


def _write_ground_truth_extras(w: SceneWriter, model: SceneModel) -> None:
    """Boxes (as annotated, and the exact ones when they differ), subsequences, the street mesh, the trajectory
    perturbation and the `synthetic` metadata."""
    c = model.config
    if len(model.boxes):
        w.set_boxes(model.boxes)
    if c.realism.box_errors:
        b = model.boxes_exact
        (w.dir / BOXES_EXACT_PATH).parent.mkdir(parents=True, exist_ok=True)
        np.savez(w.dir / BOXES_EXACT_PATH, timestamps_ns=b.timestamps_ns, instance_ids=b.instance_ids,
                 T_world_from_box=b.T_world_from_box, size_lwh=b.size_lwh, moving=b.moving, category=b.category)
    subs = _subsequences(model.original, model.lidar_ns, c.subsequence_length_m)
    if subs is not None:
        w.set_subsequences(subs)
    triangles = _export_mesh(w.dir / MESH_PATH, model.geometry) if c.export_mesh else None
    p = model.trajectory_perturbation
    (w.dir / PERTURBATION_PATH).parent.mkdir(parents=True, exist_ok=True)
    np.savez(w.dir / PERTURBATION_PATH, timestamps_ns=model.lidar_ns, drift_m=p.drift_m,
             rotation_drift_rotvec=p.rotation_drift_rotvec, jitter_m=p.jitter_m)
    w.metadata["synthetic"] = _metadata(model, triangles)
    w.metadata["time_synchronised"] = promises_synchronisation(c)
    if subs is None:
        w.metadata["synthetic"]["subsequences"] = "not written: drivepose.subsequences is missing"
