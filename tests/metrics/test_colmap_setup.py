"""COLMAP cameras (pixel convention, models) and the image pairs of a driving rig."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from drivepose.errors import MetricUnavailableError
from drivepose.model import Sensor
from drivepose_metrics._config import TriangulationConfig
from drivepose_metrics.colmap.features import ImageEntry, colmap_camera, image_pairs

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
