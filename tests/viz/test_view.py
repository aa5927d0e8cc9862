"""`drivepose view`: a Rerun recording that rerun reads back, with one subtree per pose set, the poses, points,
images, masks and boxes at their sensor times; frame selection; the one-line errors."""
from __future__ import annotations

import importlib.util
import json
import subprocess
import sys

import numpy as np
import pytest
from scene_helpers import DT_NS, EPOCH_NS
from viz_scene import N_FRAMES, posed_scene

from drivepose import open_scene
from drivepose.cli.main import main
from drivepose.geometry import se3
from drivepose.model import Boxes


def moving_box() -> Boxes:
    t = EPOCH_NS + np.arange(N_FRAMES, dtype=np.int64) * DT_NS
    T = np.stack([se3.make(np.eye(3), [1012.0 + i, 2001.0, 30.8]) for i in range(N_FRAMES)])
    return Boxes(t, np.ones(N_FRAMES, np.int64), T, np.tile([4.0, 2.0, 1.6], (N_FRAMES, 1)), np.ones(N_FRAMES, bool),
                 np.array(["car"] * N_FRAMES))


def read_back(path):
    """{entity path: [(sensor_time ns or None, {component: value}), ...]} of a recording, in time order."""
    rr = pytest.importorskip("rerun")
    if not hasattr(getattr(rr, "chunk", None), "RrdReader"):
        pytest.skip(f"rerun-sdk {rr.__version__} has no rerun.chunk.RrdReader to read a recording back")
    rows: dict[str, list] = {}
    for chunk in rr.chunk.RrdReader(path).store().stream().to_chunks():
        batch = chunk.to_record_batch().to_pydict()
        times = batch.get("sensor_time", [None] * chunk.num_rows)
        for k in range(chunk.num_rows):
            t = None if times[k] is None else int(np.datetime64(times[k], "ns").astype(np.int64))
            rows.setdefault(chunk.entity_path, []).append((t, {c: v[k] for c, v in batch.items() if ":" in c}))
    return {e: sorted(r, key=lambda x: -1 if x[0] is None else x[0]) for e, r in rows.items()}


def test_view_writes_a_recording_with_each_pose_set_at_sensor_time(tmp_path, capsys):
    pytest.importorskip("rerun")
    path, _ = posed_scene(tmp_path / "scene", masks=True, boxes=moving_box(), cameras=2)
    out = tmp_path / "drive.rrd"
    assert main(["view", str(path), "--poses", "ground_truth,perturbed", "--every", "2", "--max-frames", "1",
                 "--image-downscale", "2", "--out", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["file"] == str(out) and doc["bytes"] == out.stat().st_size > 0
    assert doc["frames"] == {"lidar": 1, "cam_0": 1, "cam_1": 1}
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary file left
    rows = read_back(out)  # skips with an SDK too old to read recordings back
    verify = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(out)], capture_output=True,
                            text=True, timeout=120)  # the viewer's own loader decodes every archetype
    assert verify.returncode == 0, verify.stdout + verify.stderr
    for ps in ("ground_truth", "perturbed"):
        for entity in ("trajectory", "lidar", "cam_0", "cam_0/image", "cam_0/image/mask", "cam_1/image"):
            assert f"/world/{ps}/{entity}" in rows, entity
    assert "/world/original/lidar" not in rows and "/world/boxes" in rows

    scene = open_scene(path)
    origin = np.asarray(doc["origin"])
    for ps in ("ground_truth", "perturbed"):
        poses = scene.pose_set(ps)
        # --every 2 --max-frames 1: frame 0 of each sensor
        (t, transform), = rows[f"/world/{ps}/cam_0"]
        assert t == int(scene.frames("cam_0").timestamps_ns[0])
        T = poses.T_world_from_sensor("cam_0", t)[0]
        np.testing.assert_allclose(transform["Transform3D:translation"][0], T[:3, 3] - origin, atol=1e-4)
        np.testing.assert_allclose(np.reshape(transform["Transform3D:mat3x3"][0], (3, 3), order="F"), T[:3, :3],
                                   atol=1e-6)
        (t, cloud), = rows[f"/world/{ps}/lidar"]
        assert t == int(scene.frames("lidar").timestamps_ns[0])
        world = se3.transform_points(poses.T_world_from_sensor("lidar", t)[0],
                                     scene.load_points("lidar", 0)[:, :3].astype(np.float64))
        np.testing.assert_allclose(cloud["Points3D:positions"], world - origin, atol=1e-4)
        statics = [c for t, c in rows[f"/world/{ps}/cam_0/image"] if t is None]
        K = np.reshape(statics[0]["Pinhole:image_from_camera"][0], (3, 3), order="F")
        K_half = scene.sensors["cam_0"].camera.downscaled(2).K
        np.testing.assert_allclose(K[:2, 2], K_half[:2, 2] + 0.5, atol=1e-5)  # Rerun: pixel centres at +0.5
        images = [c for t, c in rows[f"/world/{ps}/cam_0/image"] if t is not None]
        assert len(images) == 1 and images[0]["EncodedImage:media_type"] == ["image/jpeg"]
    (_, boxes), = rows["/world/boxes"]
    np.testing.assert_allclose(boxes["Boxes3D:centers"], [[1012.0 - origin[0], 2001.0 - origin[1],
                                                           30.8 - origin[2]]], atol=1e-4)
    np.testing.assert_allclose(boxes["Boxes3D:half_sizes"], [[2.0, 1.0, 0.8]])


def test_view_frame_selection_and_default_file(tmp_path, capsys, monkeypatch):
    pytest.importorskip("rerun")
    path, _ = posed_scene(tmp_path / "scene")
    monkeypatch.chdir(tmp_path)
    assert main(["view", str(path), "--poses", "original", "--every", "2", "--no-images", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["file"] == "scene.rrd" and (tmp_path / "scene.rrd").stat().st_size > 0
    assert doc["frames"] == {"lidar": 2, "cam_0": 2}  # frames 0 and 2 of 4
    rows = read_back(tmp_path / "scene.rrd")
    assert [t for t, _ in rows["/world/original/lidar"]] == [EPOCH_NS, EPOCH_NS + 2 * DT_NS]
    assert all(t is None for t, _ in rows["/world/original/cam_0/image"])  # the frustum only, no image


def test_view_bad_options_and_missing_rerun_fail_in_one_line(tmp_path, capsys, monkeypatch):
    path, _ = posed_scene(tmp_path / "scene")
    if importlib.util.find_spec("rerun") is not None:
        assert main(["view", str(path), "--poses", "original", "--every", "0", "--out", str(tmp_path / "x.rrd")]) == 1
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "--every 0 keeps no frame" in err and "fix:" in err
        assert not (tmp_path / "x.rrd").exists()
    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` now fails as if not installed
    assert main(["view", str(path), "--poses", "original"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "needs rerun-sdk" in err and "pip install 'drivepose[view]'" in err


def test_an_interrupted_recording_leaves_no_file(tmp_path, capsys, monkeypatch):
    pytest.importorskip("rerun")
    from drivepose.viz import rerun_view

    path, _ = posed_scene(tmp_path / "scene")
    calls = []

    def fail_on_second_frame(self, t, sensor, i):
        calls.append(i)
        if len(calls) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(rerun_view._Writer, "log_frame", fail_on_second_frame)
    out = tmp_path / "out" / "drive.rrd"
    assert main(["view", str(path), "--poses", "original", "--out", str(out)]) == 130
    assert len(calls) == 2 and list(out.parent.iterdir()) == []


def test_fisheyes_get_their_images_without_a_pinhole_frustum(tmp_path, capsys):
    pytest.importorskip("rerun")
    pytest.importorskip("open3d")
    from drivepose.progress import NullProgress
    from drivepose_adapters.synthetic import Config, SyntheticAdapter

    scene = tmp_path / "scene"
    SyntheticAdapter(Config(preset="kitti360-tiny", fisheyes=True, frames=4, length_m=3.0, subsequence_length_m=1.0,
                            moving_objects=0, pedestrians=0)).convert(None, None, scene, NullProgress())
    out = tmp_path / "fish.rrd"
    assert main(["view", str(scene), "--poses", "ground_truth", "--max-frames", "1", "--out", str(out),
                 "--json"]) == 0
    capsys.readouterr()
    rows = read_back(out)

    def components(entity):
        return {c for _, row in rows[f"/world/ground_truth/{entity}"] for c in row}

    assert any(c.startswith("Pinhole:") for c in components("image_00/image"))
    fisheye = components("image_02/image")
    assert not any(c.startswith("Pinhole:") for c in fisheye) and "EncodedImage:blob" in fisheye
    assert "/world/ground_truth/image_02" in rows  # its pose
    info = " ".join(str(v) for _, row in rows["/info"] for v in row.values())
    assert "image_02, image_03" in info
