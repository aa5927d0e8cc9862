"""What the synthetic street contains and how it is annotated: specular paint and glass, annotation errors of the
boxes, pedestrians, and the scene metadata that records them."""
from __future__ import annotations

import json

import numpy as np
import pytest

import drivepose
from drivepose.dynamic import boxes_at, camera_mask, points_in_boxes
from drivepose.geometry import se3
from drivepose.progress import NullProgress

pytest.importorskip("open3d")
pytest.importorskip("trimesh")

from drivepose_adapters.synthetic import PRESETS, Config, SyntheticAdapter, build, render, shading, traffic
from drivepose_adapters.synthetic import adapter as adapter_module
from drivepose_adapters.synthetic import world as W
from drivepose_adapters.synthetic.config import Realism, resolve
from drivepose_adapters.synthetic.road import CURB_HEIGHT, LANE_WIDTH, ROAD_HALF_WIDTH

MARGIN_M = Config().dynamic_mask_margin_m


def tiny_model(**fields):
    return build(resolve(Config(**{"preset": "tiny", **fields})))


@pytest.fixture(scope="module")
def model():
    """Tiny street, larger images (masks resolve centimetres), one moving car, four pedestrians, imperfect boxes."""
    return tiny_model(width=320, height=200, moving_objects=1, pedestrians=4,
                      realism=Realism(specular=True, box_errors=True))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("synthetic_content") / "scene"
    config = Config(preset="tiny", frames=6, length_m=4.0, moving_objects=1, pedestrians=2,
                    realism=Realism(specular=True, box_errors=True))
    SyntheticAdapter(config).convert(None, None, out, NullProgress())
    return drivepose.open_scene(out)


def people(model):
    return [obj for obj in model.moving if obj.category == "pedestrian"]


def lateral_offsets(road, points_world: np.ndarray) -> np.ndarray:
    """Signed distance of points from the road's centreline (left positive)."""
    s = np.arange(road.s_min, road.s_max, 0.02)
    centre = road.point(s)
    k = np.argmin(((points_world[:, None, :2] - centre[None, :, :2]) ** 2).sum(-1), axis=1)
    th = road.heading(s[k])
    return ((points_world[:, :2] - centre[k, :2]) * np.stack([-np.sin(th), np.cos(th)], -1)).sum(1)


# --- specular surfaces ---------------------------------------------------------------------------------------------
def _colour_from(renderer, origin, target):
    d = (target - origin) / np.linalg.norm(target - origin)
    hits = renderer.intersect(origin, d[None])
    assert hits.hit[0] and np.linalg.norm(hits.points[0] - target) < 0.02
    _, _, material = renderer.shader.materials(hits.obj, hits.local, hits.points)
    return renderer.radiance(hits, d[None])[0], int(material[0])


def _views_of_parked_car(model):
    """A point on a parked car's side window and one on its roof, with their outward normals."""
    shape, T = model.layout.parked[0]
    top = -shape.height / 2 + 0.95
    cx0, cx1 = -shape.length / 2 + 0.55, shape.length / 2 - 1.25
    x = (cx0 + cx1) / 2 + 0.3
    window = se3.transform_points(T, np.array([[x, shape.width / 2 - 0.08, top + 0.25]]))[0]
    roof = se3.transform_points(T, np.array([[x, 0.0, shape.height / 2]]))[0]
    return (window, T[:3, 1]), (roof, T[:3, 2])


def test_specular_paint_and_glass_change_colour_with_the_viewing_direction(model):
    renderer = adapter_module._renderer(model)
    up = np.array([0.0, 0.0, 1.0])
    (window, side), (roof, _) = _views_of_parked_car(model)
    # the window seen almost head on and from high above; the roof from above and at a grazing angle
    views = {"window": (window, window + 4 * side + 0.2 * up, window + 4 * (0.42 * side + 0.9 * up)),
             "roof": (roof, roof + 4 * (0.17 * side + 0.98 * up), roof + 4 * (0.94 * side + 0.34 * up))}
    change = {}
    for name, (target, a, b) in views.items():
        renderer.shader.specular = False
        off_a, material = _colour_from(renderer, a, target)
        off_b, _ = _colour_from(renderer, b, target)
        assert np.abs(off_a - off_b).max() < 2e-3  # diffuse alone: the same colour from everywhere
        assert material == (shading.GLASS if name == "window" else shading.PAINT)
        renderer.shader.specular = True
        on_a, _ = _colour_from(renderer, a, target)
        on_b, _ = _colour_from(renderer, b, target)
        change[name] = float(np.abs(on_a - on_b).max())
        assert np.abs(on_a - off_a).max() < 0.1  # head on, glass and paint mirror only 4-6 % of the sky
    assert change["window"] > 0.03 and change["roof"] > 0.02, change


def test_specular_switch_off_keeps_the_view_independent_shading(model):
    shader = adapter_module._renderer(model).shader
    rng = np.random.default_rng(0)
    n = 200
    albedo = rng.uniform(0, 1, (n, 3)).astype(np.float32)
    normals = rng.normal(size=(n, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    directions = -normals + 0.5 * rng.normal(size=(n, 3)).astype(np.float32)
    material = rng.integers(0, 3, n).astype(np.uint8)
    lit = np.ones(n)
    shader.specular = False
    plain = shader.shade(albedo, normals, lit)
    np.testing.assert_array_equal(shader.shade(albedo, normals, lit, directions, material), plain)
    shader.specular = True
    glossy = shader.shade(albedo, normals, lit, directions, material)
    np.testing.assert_allclose(glossy[material == shading.MATTE], plain[material == shading.MATTE], atol=1e-6)
    assert np.abs(glossy - plain)[material == shading.GLASS].max() > 0.05


# --- annotation errors -------------------------------------------------------------------------------------------
def test_annotated_boxes_carry_constant_errors_and_per_frame_jitter(model):
    exact, noisy = model.boxes_exact, model.boxes
    assert noisy is not exact and len(noisy) == len(exact)
    np.testing.assert_array_equal(noisy.instance_ids, exact.instance_ids)
    np.testing.assert_array_equal(noisy.moving, exact.moving)
    for obj in model.moving:  # the exact boxes follow the rendered objects
        rows = exact.instance_ids == obj.instance_id
        np.testing.assert_array_equal(exact.T_world_from_box[rows], obj.T_world_from_box)
    for instance in np.unique(exact.instance_ids):
        rows = np.flatnonzero(exact.instance_ids == instance)
        T_exact_from_noisy = np.einsum("nji,njk->nik", exact.T_world_from_box[rows][:, :3, :3],
                                       noisy.T_world_from_box[rows][:, :3, :3])
        offsets = np.einsum("nji,nj->ni", exact.T_world_from_box[rows][:, :3, :3],
                            noisy.T_world_from_box[rows][:, :3, 3] - exact.T_world_from_box[rows][:, :3, 3])
        constant = offsets.mean(0)
        assert 0.04 < np.linalg.norm(constant) < 0.11
        assert 0.01 < (offsets[:, :2] - constant[:2]).std() < 0.035  # jitter sigma 2 cm per horizontal axis
        heading = np.degrees(np.arctan2(T_exact_from_noisy[:, 1, 0], T_exact_from_noisy[:, 0, 0]))
        assert 0.85 < abs(heading.mean()) < 2.15
        ratio = noisy.size_lwh[rows] / exact.size_lwh[rows]
        assert np.all(np.abs(ratio - 1) > 0.029) and np.all(np.abs(ratio - 1) < 0.051)


def test_imperfect_boxes_change_the_dynamic_mask_by_the_expected_area(model):
    cameras = [s for s in model.sensors if s.kind == "camera"]
    best = (0, None)
    for s in cameras:
        T = model.ground_truth.T_world_from_sensor(s.name, model.camera_ns[s.name])
        for i, t in enumerate(model.camera_ns[s.name]):
            exact = camera_mask(s.camera, T[i], boxes_at(model.boxes_exact, int(t)), MARGIN_M)
            if exact.sum() > best[0]:
                best = (int(exact.sum()), (s, T[i], int(t), exact))
    assert best[1] is not None and best[0] > 500
    s, T, t, exact = best[1]
    noisy = camera_mask(s.camera, T, boxes_at(model.boxes, t), MARGIN_M)
    changed = (exact ^ noisy).sum() / exact.sum()
    # centimetre offsets and a few per cent of size move the outline of a metre-sized box by a few per cent
    assert 0.01 < changed < 0.25, changed
    # the boxes with errors still cover nearly all of the object
    assert (exact & noisy).sum() / exact.sum() > 0.85


def test_exact_boxes_are_the_boxes_without_errors(model):
    plain = tiny_model(width=320, height=200, moving_objects=1, pedestrians=4)
    assert plain.boxes is plain.boxes_exact
    np.testing.assert_array_equal(plain.boxes.T_world_from_box, model.boxes_exact.T_world_from_box)
    np.testing.assert_array_equal(plain.boxes.size_lwh, model.boxes_exact.size_lwh)


# --- pedestrians ---------------------------------------------------------------------------------------------------
def test_pedestrian_counts_of_the_presets():
    for name, preset in PRESETS.items():
        expected = 0 if preset.get("dataset") is None else 2 if name.endswith("-tiny") else 4
        assert resolve(Config(preset=name)).pedestrians == expected, name


def test_pedestrians_walk_on_the_pavements_and_cross_at_the_zebra(model):
    persons = people(model)
    assert len(persons) == 4
    boxes = model.boxes_exact
    seconds = (model.lidar_ns - model.lidar_ns[0]) * 1e-9
    crossing = 0
    for j, obj in enumerate(persons):
        rows = boxes.instance_ids == obj.instance_id
        assert boxes.moving[rows].all() and (boxes.category[rows] == "pedestrian").all()
        length, width, height = obj.shape.size_lwh
        assert 0.25 < length < 0.8 and 0.4 < width < 0.7 and 1.5 < height < 1.95
        centre = obj.T_world_from_box[:, :3, 3]
        speed = np.linalg.norm(np.diff(centre, axis=0), axis=1) / np.diff(seconds)
        assert np.all(speed > 0.98) and np.all(speed < 1.63), speed  # 1.0-1.6 m/s along the pavement
        assert np.allclose(obj.T_world_from_box[:, :3, 2], [0, 0, 1])  # upright
        y = lateral_offsets(model.road, centre)
        if j % 2 == 0:  # on the pavement, clear of tree trunks and facades
            assert np.all(np.abs(y) - ROAD_HALF_WIDTH > 1.7) and np.all(np.abs(y) - ROAD_HALF_WIDTH < 2.9)
        else:  # the tiny drive stops short of its zebra: the crossing is about half done mid-drive
            crossing += 1
            assert np.all(np.abs(y) < ROAD_HALF_WIDTH) and np.abs(y).min() < LANE_WIDTH
            lateral_speed = np.abs(np.diff(y)) / np.diff(seconds)
            np.testing.assert_allclose(lateral_speed, speed, rtol=0.05)
    assert crossing == 2


def test_pedestrian_feet_stand_on_the_ground(model):
    for obj in people(model):
        T = obj.T_world_from_box
        feet = T[:, :3, 3] - np.array([0.0, 0.0, obj.shape.height / 2])
        y = lateral_offsets(model.road, feet)
        # road height at the nearest centreline point: recover s by projecting on the centreline samples
        s = np.arange(model.road.s_min, model.road.s_max, 0.02)
        k = np.argmin(((feet[:, None, :2] - model.road.point(s)[None, :, :2]) ** 2).sum(-1), axis=1)
        ground = model.road.height(s[k]) + np.where(np.abs(y) >= ROAD_HALF_WIDTH, CURB_HEIGHT, 0.0)
        assert np.abs(feet[:, 2] - ground).max() < 0.02


def test_pedestrians_are_seen_by_the_cameras_and_the_lidar(model):
    renderer = adapter_module._renderer(model)
    persons = people(model)
    pedestrian_boxes = model.boxes_exact.select(model.boxes_exact.category == "pedestrian")
    lidar = model.rig.lidar
    directions = render.lidar_directions(lidar.beams, lidar.azimuth_steps, lidar.min_elevation_deg,
                                         lidar.max_elevation_deg)
    T_lidar = model.ground_truth.T_world_from_sensor(lidar.name, model.lidar_ns)
    t0 = int(model.lidar_ns[0])
    points = renderer.render_lidar(directions, T_lidar[0], lidar.max_range_m,
                                   traffic.scene_at(persons, model.lidar_ns, t0))
    world = se3.transform_points(T_lidar[0], points[:, :3].astype(np.float64))
    assert points_in_boxes(world, boxes_at(pedestrian_boxes, t0), 0.02).sum() >= 5  # a 16-beam LiDAR
    seen = 0
    for s in model.sensors:
        if s.kind != "camera":
            continue
        t = int(model.camera_ns[s.name][0])
        T = model.ground_truth.T_world_from_sensor(s.name, model.camera_ns[s.name])[0]
        rays = render.CameraRays.of(s.camera, 1)
        with_people = renderer.render_camera(rays, T, traffic.scene_at(persons, model.lidar_ns, t))
        without = renderer.render_camera(rays, T, None)
        changed = np.abs(with_people.astype(int) - without).max(axis=2) > 0
        mask = camera_mask(s.camera, T, boxes_at(pedestrian_boxes, t), 0.05)
        assert not (changed & ~mask).any()  # people change pixels only where they are
        seen += int(changed.sum())
    assert seen > 200


def test_person_shading_has_clothes_skin_and_hair(model):
    person = people(model)[0]
    oids = sorted({oid for oid, *_ in person.parts})
    kinds = model.table.arrays()[0][oids]
    assert (kinds == W.PERSON).all() and len(oids) == 3  # trousers, top, head
    head = next(oid for oid in oids if model.table.params[oid][W.P_PART] == W.PART_HEAD)
    r = model.table.params[head][W.P_RADIUS]
    local = np.array([[r, 0, 0], [0, 0, r], [-r, 0, 0]], np.float32)  # face, crown, back of the head
    shader = adapter_module._renderer(model).shader
    rgb, _ = shader.albedo(np.full(3, head), local, local)
    np.testing.assert_allclose(rgb[0], person.shape.skin, rtol=0.1)
    np.testing.assert_allclose(rgb[1], person.shape.hair, atol=1e-6)


# --- the written scene -------------------------------------------------------------------------------------------
def test_scene_records_annotated_boxes_exact_boxes_and_the_content(scene):
    meta = scene.metadata["synthetic"]
    assert meta["pedestrians"] == 2 and meta["moving_objects"] == 1 and meta["parked_cars"] > 0
    assert meta["realism"]["specular"] is True and meta["realism"]["box_errors"] is True
    assert meta["realism"]["vignetting"] is False and "exposure_time_ms" in meta["realism"]
    errors = meta["box_errors"]
    assert errors["centre_offset_m"] == [0.05, 0.10] and errors["heading_error_deg"] == [1.0, 2.0]
    assert 0.03 < errors["centre_error_rms_m"] < 0.15
    json.dumps(meta)  # plain JSON types
    boxes = scene.boxes()
    exact = np.load(scene.path / errors["exact_boxes"])
    np.testing.assert_array_equal(exact["instance_ids"], boxes.instance_ids)
    assert set(boxes.category[boxes.moving]) == {"car", "pedestrian"}
    offset = np.linalg.norm(exact["T_world_from_box"][:, :3, 3] - boxes.T_world_from_box[:, :3, 3], axis=1)
    assert offset.min() > 0.0 and 0.03 < offset.mean() < 0.15
    # the masks are those of the annotated boxes
    camera = scene.cameras()[0]
    for i, t in enumerate(scene.frames(camera).timestamps_ns):
        T = scene.pose_set("ground_truth").T_world_from_sensor(camera, t)[0]
        expected = camera_mask(scene.sensors[camera].camera, T, boxes_at(boxes, int(t)), MARGIN_M)
        np.testing.assert_array_equal(scene.load_mask(camera, i), expected)


def test_scene_without_the_switches_writes_no_exact_boxes(tmp_path):
    out = tmp_path / "plain"
    SyntheticAdapter(Config(preset="tiny", frames=3, length_m=2.0, width=32, height=24)).convert(
        None, None, out, NullProgress())
    meta = drivepose.open_scene(out).metadata["synthetic"]
    assert meta["box_errors"] is None and meta["pedestrians"] == 0
    assert not (out / adapter_module.BOXES_EXACT_PATH).exists()
