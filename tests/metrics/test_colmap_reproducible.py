"""Two fresh feature databases of one scene are the same with the default settings: image ids in the scene's
order, identical keypoints and verified pairs (docs/metrics.md, "Reproducibility")."""
from __future__ import annotations

import hashlib
import sqlite3
from pathlib import Path

import pytest

pytest.importorskip("pycolmap")


def _content(db_path: Path) -> tuple[list[str], dict[str, str], dict[tuple[str, str], str]]:
    """Image names in id order, keypoints per image name, verified geometry per (name, name) pair."""
    con = sqlite3.connect(db_path)
    names = dict(con.execute("select image_id, name from images"))
    keypoints = {names[i]: hashlib.sha1(d).hexdigest() for i, d in con.execute("select image_id, data from keypoints")}
    pairs = {}
    for pair_id, data in con.execute("select pair_id, data from two_view_geometries"):
        second = pair_id % 2147483647
        pairs[(names[(pair_id - second) // 2147483647], names[second])] = hashlib.sha1(data or b"").hexdigest()
    con.close()
    return [names[i] for i in sorted(names)], keypoints, pairs


def test_fresh_feature_databases_are_identical(tiny_scene_master, tmp_path, monkeypatch):
    import pycolmap

    from drivepose import open_scene
    from drivepose.progress import NullProgress
    from drivepose_metrics._config import ReprojectionConfig
    from drivepose_metrics.colmap.features import ensure_features, scene_images

    threads = []
    extract = pycolmap.extract_features

    def recording(*args, **kwargs):
        threads.append(kwargs["extraction_options"].num_threads)
        return extract(*args, **kwargs)

    # The tiny scene's images are too few and too small for thread timing to reorder them reliably, so the test
    # also checks what makes the order fixed on large scenes: extraction on one thread.
    monkeypatch.setattr(pycolmap, "extract_features", recording)
    scene = open_scene(tiny_scene_master)
    config = ReprojectionConfig()
    runs = [_content(ensure_features(scene, config, tmp_path / f"cache-{k}", NullProgress()).path) for k in (0, 1)]
    order = [im.name for im in scene_images(scene, config)]
    assert runs[0][0] == runs[1][0] == order  # ids follow the scene's image order, not thread timing
    assert runs[0][1] == runs[1][1] and runs[0][2] == runs[1][2] and len(runs[0][2]) > 10
    assert threads and set(threads) == {1}
