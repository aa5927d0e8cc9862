"""Two processes asking for the same scene's COLMAP caches at the same moment (the bench's workers): the feature
database is built once and only read afterwards, and a triangulation of one key is computed once."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

pytest.importorskip("pycolmap")


def _ask_at_once(scene_path: str, cache: str, pose_set: str, barrier, results) -> None:
    """Runs in a spawned process: features, then a triangulation, each started together with the other process."""
    try:
        from drivepose import open_scene
        from drivepose.progress import NullProgress
        from drivepose_metrics._cache import STATS
        from drivepose_metrics._config import ReprojectionConfig
        from drivepose_metrics.colmap.features import ensure_features
        from drivepose_metrics.colmap.triangulation import triangulate

        scene = open_scene(scene_path)
        config = ReprojectionConfig(num_threads=1)
        barrier.wait(timeout=300)
        db = ensure_features(scene, config, Path(cache), NullProgress())
        barrier.wait(timeout=300)
        tri = triangulate(scene, scene.pose_set(pose_set), None, config, Path(cache), NullProgress())
        results.put(("ok", dict(STATS), str(db.path), tri.key, int(tri.summary["images"]), db.cached))
    except BaseException as e:  # noqa: BLE001 - reported to the test
        results.put(("error", f"{type(e).__name__}: {e}"))


def test_two_processes_build_the_feature_database_once(tiny_scene_master, tmp_path):
    import multiprocessing

    from drivepose import open_scene

    scene_path = tmp_path / "tiny"
    shutil.copytree(tiny_scene_master, scene_path, symlinks=True)
    scene = open_scene(scene_path)
    scene.write_pose_set(scene.pose_set("ground_truth").copy(name="gt-copy", method="same content"))
    ctx = multiprocessing.get_context("spawn")
    barrier, results = ctx.Barrier(2), ctx.Queue()
    workers = [ctx.Process(target=_ask_at_once, args=(str(scene_path), str(tmp_path / "cache"), name, barrier,
                                                      results)) for name in ("ground_truth", "gt-copy")]
    for w in workers:
        w.start()
    out = [results.get(timeout=600) for _ in workers]
    for w in workers:
        w.join(timeout=60)
    assert all(o[0] == "ok" for o in out), out
    stats = [o[1] for o in out]
    # one process built the database, the other waited for it and reused it
    assert sum(s.get("features.computed", 0) for s in stats) == 1
    assert sorted(o[5] for o in out) == [False, True]
    assert out[0][2] == out[1][2]
    # the two pose sets have the same content, hence one triangulation key: computed once, reused once
    assert out[0][3] == out[1][3]
    assert sum(s.get("triangulation.computed", 0) for s in stats) == 1
    assert out[0][4] == out[1][4] > 0
    left = [p.name for p in (tmp_path / "cache" / "triangulation").iterdir() if p.name.startswith(".work")]
    assert not left  # each triangulation's COLMAP output folder was its own and is gone


def test_triangulation_never_opens_the_shared_database(tiny_scene_master, tmp_path, monkeypatch):
    """COLMAP opens a database with statements that take SQLite's write lock: two processes opening one file at
    the same moment fail ("database is locked", reported as "No registered database factory succeeded"). So each
    triangulation works on its own copy of the (complete, never modified) shared database."""
    import pycolmap

    from drivepose import open_scene
    from drivepose.progress import NullProgress
    from drivepose_metrics._config import ReprojectionConfig
    from drivepose_metrics.colmap.features import ensure_features
    from drivepose_metrics.colmap.triangulation import triangulate

    scene = open_scene(tiny_scene_master)
    config = ReprojectionConfig(num_threads=1)
    shared = ensure_features(scene, config, tmp_path / "cache", NullProgress()).path
    opened = []
    real_open, real_triangulate = pycolmap.Database.open, pycolmap.triangulate_points

    def spy_open(path, *args, **kwargs):
        opened.append(Path(path))
        return real_open(path, *args, **kwargs)

    def spy_triangulate(reconstruction, database_path, *args, **kwargs):
        opened.append(Path(database_path))
        return real_triangulate(reconstruction, database_path, *args, **kwargs)

    monkeypatch.setattr(pycolmap.Database, "open", staticmethod(spy_open))
    monkeypatch.setattr(pycolmap, "triangulate_points", spy_triangulate)
    tri = triangulate(scene, scene.pose_set("ground_truth"), None, config, tmp_path / "cache", NullProgress())
    assert tri.summary["points"] > 0 and len(opened) >= 2
    assert all(p.resolve() != shared.resolve() for p in opened), opened
    assert not any(p.exists() for p in opened)  # the copies went with the triangulation's temporary folder
