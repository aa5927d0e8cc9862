"""COLMAP cameras (pixel convention, models) and the image pairs of a driving rig."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from drivepose.errors import MetricUnavailableError
from drivepose.model import Sensor
from drivepose_metrics._config import TriangulationConfig
from drivepose_metrics.colmap.features import ImageEntry, cameras_left_out, colmap_camera, image_pairs, scene_images

K = np.array([[100.0, 0, 63.5], [0, 101.0, 47.5], [0, 0, 1]])


def scene_with(sensor: Sensor):
    return SimpleNamespace(sensors={sensor.name: sensor})


def test_colmap_camera_shifts_the_principal_point_by_half_a_pixel():
    model, params = colmap_camera(scene_with(Sensor("c", "camera", 128, 96, K)), "c")
    assert model == "PINHOLE" and params == [100.0, 101.0, 64.0, 48.0]


def test_colmap_camera_models_for_distortion():
    d = {"k1": -0.3, "k2": 0.1, "p1": 1e-3, "p2": -1e-3}
    model, params = colmap_camera(scene_with(Sensor("c", "camera", 128, 96, K, "opencv", d)), "c")
    assert model == "OPENCV" and params == [100.0, 101.0, 64.0, 48.0, -0.3, 0.1, 1e-3, -1e-3]
    model, params = colmap_camera(scene_with(Sensor("c", "camera", 128, 96, K, "opencv", {**d, "k3": 0.02})), "c")
    assert model == "FULL_OPENCV" and params[4:] == [-0.3, 0.1, 1e-3, -1e-3, 0.02, 0.0, 0.0, 0.0]
    skewed = K.copy()
    skewed[0, 1] = 0.5
    with pytest.raises(MetricUnavailableError, match="skew"):
        colmap_camera(scene_with(Sensor("c", "camera", 128, 96, skewed)), "c")


MEI = {"xi": 2.2, "k1": 0.02, "k2": 1.6, "p1": 4e-4, "p2": 4e-4}


def test_fisheye_cameras_are_left_out_of_colmap_with_their_reason():
    """COLMAP has no MEI model: unconfigured cameras skip the fisheye, a configured fisheye is unavailable."""
    fisheye = Sensor("image_02", "camera", 140, 140, K, "mei", MEI)
    with pytest.raises(MetricUnavailableError, match="camera image_02 uses the mei model"):
        colmap_camera(scene_with(fisheye), "image_02")
    frame = SimpleNamespace(path="/s/sensors/x/data/0.png", index=0, timestamp_ns=1, mask_path=None)
    pinhole = Sensor("image_00", "camera", 128, 96, K)
    scene = SimpleNamespace(path="/s", sensors={"image_00": pinhole, "image_02": fisheye},
                            cameras=lambda: ["image_00", "image_02"], frames=lambda cam: [frame])
    assert cameras_left_out(scene, TriangulationConfig()) == {
        "image_02": "camera image_02 uses the mei model, which COLMAP does not have"}
    assert {im.sensor for im in scene_images(scene, TriangulationConfig())} == {"image_00"}
    assert cameras_left_out(scene, TriangulationConfig(cameras=("image_00",))) == {}
    only_fisheye = SimpleNamespace(path="/s", sensors={"image_02": fisheye}, cameras=lambda: ["image_02"],
                                   frames=lambda cam: [frame])
    with pytest.raises(MetricUnavailableError, match="no camera COLMAP can model.*mei"):
        scene_images(only_fisheye, TriangulationConfig())


def entries(camera: str, n: int, offset_ns: int = 0):
    return [ImageEntry(f"{camera}/data/{i:06d}.png", camera, i, 1_000_000_000 + i * 100_000_000 + offset_ns,
                       None, None) for i in range(n)]


def test_rig_pairs_are_sequential_within_a_camera_and_by_time_across_cameras():
    images = entries("a", 20) + entries("b", 20, offset_ns=10_000_000)
    pairs = set(image_pairs(images, TriangulationConfig(match_window=3, cross_camera_window=1)))
    assert ("a/data/000004.png", "a/data/000007.png") in pairs
    assert ("a/data/000004.png", "a/data/000008.png") not in pairs
    assert ("a/data/000004.png", "b/data/000004.png") in pairs  # 10 ms apart
    assert ("a/data/000004.png", "b/data/000003.png") in pairs  # 90 ms apart: within one frame period
    assert ("a/data/000004.png", "b/data/000006.png") not in pairs
    exhaustive = image_pairs(images, TriangulationConfig(pairing="exhaustive"))
    assert len(exhaustive) == 40 * 39 // 2 and len(pairs) < len(exhaustive)
