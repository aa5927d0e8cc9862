"""`reprojection`, `track-length`, `p2m`, `prec` on a tiny synthetic scene: sensitivity, caching, CLI, failures."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pycolmap")
pytest.importorskip("open3d")

from drivepose import open_scene
from drivepose.geometry import se3
from drivepose.model import PoseSet
from drivepose.progress import NullProgress
from drivepose_metrics._cache import STATS
from drivepose_metrics.colmap import ReprojectionError, TrackLength
from drivepose_metrics.lidar import PointToMesh, Precision

SHIFT = (2.0, 0.20)  # degrees, metres on every camera extrinsic


def shifted(gt: PoseSet, scene, name: str, angle_deg: float, distance_m: float, seed: int = 7) -> PoseSet:
    rng = np.random.default_rng(seed)
    ext = {s: T @ se3.random_perturbation(rng, angle_deg, distance_m) if scene.sensors[s].kind == "camera"
           else T.copy() for s, T in gt.extrinsics.items()}
    return PoseSet(name, gt.reference_sensor, ext, gt.trajectory, metadata={"test": "camera extrinsics shifted"})


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    """A tiny synthetic scene at 192x128 (the 96x64 default gives too few SIFT points for a mesh), with a pose set
    `shifted` whose camera extrinsics are off by 2 deg / 20 cm. Read-only: copy it to write."""
    from drivepose_adapters.synthetic import SyntheticAdapter

    out = tmp_path_factory.mktemp("metrics") / "tiny192"
    SyntheticAdapter(SyntheticAdapter.Config(preset="tiny", seed=0, width=192, height=128, supersample=2)).convert(
        None, None, out, NullProgress())
    scene = open_scene(out)
    scene.write_pose_set(shifted(scene.pose_set("ground_truth"), scene, "shifted", *SHIFT))
    return out


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    """One cache shared by the tests of this module (features are computed once)."""
    return tmp_path_factory.mktemp("workdir")


def evaluate(metric, scene, pose_set: str, workdir: Path, subsequence=None):
    return metric.evaluate(scene, scene.pose_set(pose_set), subsequence, workdir, NullProgress())


def test_ground_truth_scores_better_than_a_shifted_pose_set(scene_dir, workdir):
    scene = open_scene(scene_dir)
    for cls in (ReprojectionError, TrackLength, PointToMesh, Precision):
        metric = cls()
        gt, bad = evaluate(metric, scene, "ground_truth", workdir), evaluate(metric, scene, "shifted", workdir)
        assert gt.available and bad.available, (cls.name, gt.reason, bad.reason)
        better = gt.value > bad.value if cls.higher_is_better else gt.value < bad.value
        assert better, f"{cls.name}: ground truth {gt.value:.4f}, shifted {bad.value:.4f}"
    rep = evaluate(ReprojectionError(), scene, "ground_truth", workdir)
    assert 0.0 < rep.value < 1.0  # px: sub-pixel with exact poses (COLMAP pixel convention handled)
    assert rep.details["points"] >= 100 and rep.unit == "px"


def test_features_are_cached_and_a_second_pose_set_only_triangulates(scene_dir, tmp_path):
    scene = open_scene(scene_dir)
    metric = ReprojectionError()
    before = STATS.copy()
    first = evaluate(metric, scene, "ground_truth", tmp_path)
    second = evaluate(metric, scene, "shifted", tmp_path)
    assert STATS["features.computed"] - before["features.computed"] == 1
    assert STATS["features.reused"] - before["features.reused"] == 1
    assert first.details["features_cached"] is False and second.details["features_cached"] is True
    assert second.details["triangulation_cached"] is False
    assert second.details["features"] == first.details["features"]  # the same database
    # track-length on the same pose set reuses the triangulation itself
    tl = evaluate(TrackLength(), scene, "shifted", tmp_path)
    assert tl.details["triangulation_cached"] is True
    assert STATS["features.computed"] - before["features.computed"] == 1


def test_ground_truth_lidar_lies_on_the_image_mesh(scene_dir, workdir):
    scene = open_scene(scene_dir)
    p2m = evaluate(PointToMesh(), scene, "ground_truth", workdir)
    prec = evaluate(Precision(), scene, "ground_truth", workdir)
    d = p2m.details
    assert d["mesh_boundary_edge_fraction"] < 0.02  # closed surface (free/occupied interface)
    assert d["median_distance_m"] < 0.3
    assert p2m.value < 0.8 and prec.value > 0.3
    assert prec.details["distances_cached"] is True  # p2m and prec share the distances
    assert d["lidar_points_observed"] < d["lidar_points"]  # points outside every camera's view are left out


def test_subsequence_triangulates_only_its_frames(scene_dir, workdir):
    scene = open_scene(scene_dir)
    sub = scene.subsequences()[0]
    expected = sum(int(sub.contains(scene.frames(c).timestamps_ns).sum()) for c in scene.cameras())
    value = evaluate(ReprojectionError(), scene, "ground_truth", workdir, sub)
    assert value.available and value.details["images"] == expected
    whole = evaluate(ReprojectionError(), scene, "ground_truth", workdir)
    assert whole.details["images"] > expected


def test_drivepose_evaluate_end_to_end(scene_dir, tmp_path, capsys):
    from drivepose.cli.main import main

    copy = tmp_path / "scene"
    shutil.copytree(scene_dir, copy, symlinks=True)
    args = ["evaluate", str(copy), "--poses", "ground_truth,shifted", "--metrics",
            "reprojection,track-length,p2m,prec", "--json"]
    assert main(args) == 0
    doc = json.loads(capsys.readouterr().out)
    values = {(r["subsequence"], r["pose_set"], r["metric"]): r for r in doc["results"]}
    assert len(values) == 8 * len(doc["subsequences"])
    assert all(r["value"] is not None for r in values.values()), values
    for sub in doc["subsequences"]:
        gt = lambda m: values[(sub, "ground_truth", m)]["value"]  # noqa: E731
        bad = lambda m: values[(sub, "shifted", m)]["value"]  # noqa: E731
        assert gt("reprojection") < bad("reprojection") and gt("p2m") < bad("p2m") and gt("prec") > bad("prec")
    # the four metrics shared one feature database, next to their own folders
    assert len(list((copy / "cache" / "metrics" / "_geometry").glob("features-*"))) == 1
    assert main(args) == 0  # rerun: every result reused
    again = json.loads(capsys.readouterr().out)
    assert all(r["cached"] for r in again["results"])


def test_unavailable_paths_give_a_reason(scene_dir, tmp_path, capsys):
    from drivepose.cli.main import main

    copy = tmp_path / "scene"
    shutil.copytree(scene_dir, copy, symlinks=True)
    assert main(["evaluate", str(copy), "--poses", "ground_truth", "--metrics", "reprojection,p2m",
                 "--set", "reprojection.min_images=1000", "--set", "p2m.min_points=100000", "--json"]) == 0
    results = json.loads(capsys.readouterr().out)["results"]
    by_metric = {r["metric"]: r for r in results}
    assert by_metric["reprojection"]["value"] is None
    assert "camera images in the subsequence; triangulation needs at least 1000" in by_metric["reprojection"]["reason"]
    assert by_metric["p2m"]["value"] is None and "COLMAP triangulated" in by_metric["p2m"]["reason"]
    assert "lower min_points" in by_metric["p2m"]["reason"]


def test_unmatchable_images_give_a_reason(tmp_path):
    """Independent noise images: SIFT finds features, nothing matches, nothing is triangulated."""
    from drivepose.errors import MetricUnavailableError
    from drivepose.testing import minimal_scene

    scene = open_scene(minimal_scene(tmp_path / "noise", frames=6, width=64, height=48))
    with pytest.raises(MetricUnavailableError, match="COLMAP triangulated 0 points"):
        evaluate(ReprojectionError(), scene, "ground_truth", tmp_path / "wd")


def test_conformance_kit(scene_dir, workdir):
    from drivepose.testing import check_metric

    for cls in (ReprojectionError, TrackLength, PointToMesh, Precision):
        value = check_metric(cls, scene_dir, workdir=workdir)  # twice, same value; details JSON-able
        assert value.available
