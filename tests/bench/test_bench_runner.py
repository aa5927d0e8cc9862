"""`run_bench` on a small hand-made scene with cheap metrics: caching, resume, optimizers, vote, selection, truth."""
from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from drivepose import open_scene
from drivepose.bench.runner import JobContext, MetricJob, SequentialExecutor, run_bench
from drivepose.bench.spec import OptimizerEntry, from_cli, load_bench_file
from drivepose.errors import ConfigError, DriveposeError
from drivepose.evaluation import runner as evaluation_runner


def spec_for(scene: Path, tmp_path: Path, poses="original,near,far", metrics="gt_distance,closeness,picky",
             **options):
    return from_cli([scene], poses, metrics, "all", tmp_path / "out", **options)


def count_calls(path: Path) -> int:
    """How many times a test plugin ran (one line per call in its counter file, see conftest.py)."""
    return len(path.read_text().split()) if path.exists() else 0


def calls(scene: Path, metric: str) -> int:
    return count_calls(scene / "cache" / "metrics" / metric / f"calls-{metric}")


def test_bench_tables_vote_selection_and_truth(bench_plugins, small_scene, tmp_path):
    doc = run_bench(spec_for(small_scene, tmp_path))
    assert doc["pose_sets"] == ["original", "near", "far"] and doc["reference"] == "ground_truth"
    # 2 subsequences x 3 metrics x (3 pose sets + the reference, scored for the correlations)
    assert doc["stats"]["metric_jobs"] == 24 and doc["stats"]["computed"] == 24
    d = doc["datasets"][0]
    assert d["name"] == "minimal" and [r["subsequence"] for r in d["rows"]] == ["0000", "0001"]
    assert "ground_truth" not in d["columns"]  # the reference is not a column unless asked
    row = d["rows"][0]
    assert row["ranks"]["gt_distance"]["near"] == 1 and row["ranks"]["closeness"]["near"] == 1
    assert row["values"]["picky"]["far"] is None and "too few points" in row["reasons"]["picky"]["far"]
    assert d["improved"]["gt_distance"]["near"] == {"improved": 2, "regressed": 0, "equal": 0, "compared": 2,
                                                    "rows": 2}
    assert d["improved"]["picky"]["far"]["compared"] == 0
    # vote: near wins gt_distance and closeness in every subsequence
    for v in d["vote"]:
        assert v["winner"] == "near" and v["votes"]["near"] >= 2
        assert "picky" in v["voting_metrics"] and "far" not in v["metric_winners"]["picky"]
        assert v["truly_best"] == "near"
    sel = d["selection"][d["scenes"][0]["label"]]
    assert sel["extrinsics_from"] == "near" and sel["subsequences"] == {"0000": "near", "0001": "near"}
    assert sel["written"] is True
    scene = open_scene(small_scene)
    selected, near = scene.pose_set("selected"), scene.pose_set("near")
    assert np.allclose(selected.trajectory.T_world_from_x, near.trajectory.T_world_from_x)  # subsequences cover all
    assert selected.metadata["method"] == "bench-vote"
    # ground truth: columns, correlations, vote accuracy
    assert {"true_error", "extrinsic_rotation_deg", "ate_rmse_m"} <= set(d["metrics"])
    assert row["values"]["true_error"]["near"] == pytest.approx(0.01, abs=1e-9)  # 1 cm, no rotation error
    assert row["values"]["ate_rmse_m"]["far"] == pytest.approx(0.05, abs=1e-9)
    gt = d["ground_truth"]
    assert gt["correlation"]["gt_distance"]["rho"] > 0.8 and gt["correlation"]["gt_distance"]["agrees"]
    assert gt["correlation"]["closeness"]["rho"] < -0.8 and gt["correlation"]["closeness"]["expected_sign"] == "-"
    assert gt["correlation"]["gt_distance"]["n"] == 8  # (original, near, far, ground_truth) x 2 subsequences
    assert gt["vote_accuracy"] == {"hits": 2, "total": 2, "rate": 1.0}
    assert gt["metric_accuracy"]["gt_distance"] == {"hits": 2, "total": 2}
    # files
    out = tmp_path / "out"
    saved = json.loads((out / "leaderboard.json").read_text())
    assert saved["datasets"][0]["vote"] == d["vote"]
    for name in ("leaderboard.md", "leaderboard.csv", "vote.md", "vote.csv", "selection.json", "bench.yaml"):
        assert (out / name).stat().st_size > 0
    assert "Spearman" in (out / "leaderboard.md").read_text()
    assert json.loads((out / "selection.json").read_text())["minimal"]["small"]["subsequences"] == sel["subsequences"]
    # the saved bench.yaml is a benchmark file: rerunning it computes nothing
    again = run_bench(load_bench_file(out / "bench.yaml"))
    assert again["stats"]["computed"] == 0 and again["datasets"][0]["vote"] == d["vote"]


def test_second_run_computes_nothing_and_changes_are_rescored(bench_plugins, small_scene, tmp_path):
    spec = spec_for(small_scene, tmp_path, plots=False)
    first = run_bench(spec)
    before = {m: calls(small_scene, m) for m in ("gt_distance", "picky")}
    second = run_bench(spec_for(small_scene, tmp_path, plots=False))
    assert second["stats"]["computed"] == 0 and second["stats"]["cached"] == first["stats"]["metric_jobs"]
    assert {m: calls(small_scene, m) for m in before} == before  # no metric was called
    assert second["datasets"][0]["rows"] == first["datasets"][0]["rows"]
    assert second["datasets"][0]["selection"]["small"]["written"] is False  # `selected` unchanged
    # a new metric config recomputes only that metric; a changed pose set only its own jobs
    third = run_bench(spec_for(small_scene, tmp_path, plots=False, metric_overrides=["gt_distance.scale=2"]))
    assert third["stats"]["computed"] == 8  # gt_distance on 2 subsequences x 4 pose sets (with the reference)
    scene = open_scene(small_scene)
    far = scene.pose_set("far")
    far.trajectory.T_world_from_x[:, 1, 3] += 0.01
    scene.write_pose_set(far, overwrite=True)
    fourth = run_bench(spec_for(small_scene, tmp_path, plots=False, metric_overrides=["gt_distance.scale=2"]))
    assert fourth["stats"]["computed"] == 2 * 3  # far: 2 subsequences x 3 metrics


def test_interrupted_bench_resumes_with_only_the_missing_jobs(bench_plugins, small_scene, tmp_path, monkeypatch):
    real = evaluation_runner.run_evaluation
    seen = []

    def crashing(*args, **kwargs):
        seen.append(1)
        if len(seen) == 7:
            raise RuntimeError("simulated crash in the middle of the metrics")
        return real(*args, **kwargs)

    monkeypatch.setattr(evaluation_runner, "run_evaluation", crashing)
    with pytest.raises(RuntimeError, match="simulated crash"):
        run_bench(spec_for(small_scene, tmp_path, plots=False))
    assert not (tmp_path / "out" / "leaderboard.json").exists()
    monkeypatch.setattr(evaluation_runner, "run_evaluation", real)
    doc = run_bench(spec_for(small_scene, tmp_path, plots=False))
    assert doc["stats"]["cached"] == 6 and doc["stats"]["computed"] == doc["stats"]["metric_jobs"] - 6


def test_optimizers_run_only_without_a_result(bench_plugins, small_scene, tmp_path):
    entries = [OptimizerEntry("shift", "shift"), OptimizerEntry("shift-big", "shift", overrides=["dx_m=0.2"])]
    doc = run_bench(spec_for(small_scene, tmp_path, poses="original,near", metrics="gt_distance", plots=False,
                             optimizers=entries))
    assert doc["pose_sets"] == ["original", "near", "shift", "shift-big"]
    assert doc["stats"]["optimizers_run"] == 2
    scene = open_scene(small_scene)
    dx = scene.pose_set("shift-big").trajectory.positions - scene.pose_set("original").trajectory.positions
    assert np.allclose(dx[:, 0], 0.2)
    assert (small_scene / "runs" / "shift-big" / "record.json").is_file()
    again = run_bench(spec_for(small_scene, tmp_path, poses="original,near", metrics="gt_distance", plots=False,
                               optimizers=entries))
    assert again["stats"]["optimizers_run"] == 0 and again["stats"]["optimizers_reused"] == 2
    assert again["stats"]["computed"] == 0
    assert count_calls(small_scene / "runs" / "shift-runs") == 2
    assert again["warnings"] == []
    changed = [OptimizerEntry("shift-big", "shift", overrides=["dx_m=0.3"])]
    warned = run_bench(spec_for(small_scene, tmp_path, poses="original", metrics="gt_distance", plots=False,
                                optimizers=changed))
    assert warned["stats"]["optimizers_run"] == 0  # existing pose set = result exists, scored as it is
    assert len(warned["warnings"]) == 1 and "another shift config" in warned["warnings"][0]
    # a plugin name in --poses is an optimizer entry with its defaults
    implicit = run_bench(spec_for(small_scene, tmp_path / "b", poses="original,shift", metrics="gt_distance",
                                  plots=False))
    assert implicit["stats"]["optimizers_run"] == 0  # pose set `shift` exists: its result is reused


def test_bad_inputs_fail_early_with_fixes(bench_plugins, small_scene, tmp_path):
    with pytest.raises(DriveposeError, match="no pose set 'nera'.*did you mean 'near'"):
        run_bench(spec_for(small_scene, tmp_path, poses="original,nera"))
    with pytest.raises(DriveposeError, match="unknown metric 'gt_distanse'"):
        run_bench(spec_for(small_scene, tmp_path, metrics="gt_distanse"))
    with pytest.raises(ConfigError, match="selected"):
        run_bench(spec_for(small_scene, tmp_path, poses="original,selected"))
    with pytest.raises(ConfigError, match="--out"):
        from_cli([small_scene, small_scene], "all", "all", "all", None)
    scene = open_scene(small_scene)
    scene.write_pose_set(scene.pose_set("near").copy(name="selected", method="hand-made"))
    with pytest.raises(DriveposeError, match="not written by drivepose bench"):
        run_bench(spec_for(small_scene, tmp_path, metrics="gt_distance", plots=False))
    doc = run_bench(spec_for(small_scene, tmp_path, metrics="gt_distance", plots=False, select=False))
    assert doc["datasets"][0]["selection"]["small"]["written"] is False
    assert scene.pose_set("selected").metadata["method"] == "hand-made"


def test_whole_scene_and_reference_column(bench_plugins, tmp_path, perturb):
    from drivepose.testing import minimal_scene

    flat = minimal_scene(tmp_path / "flat", frames=6, subsequences=False)
    perturb(flat, "near", 0.01)
    doc = run_bench(spec_for(flat, tmp_path, poses="original,near,ground_truth", metrics="gt_distance",
                             plots=False))
    d = doc["datasets"][0]
    assert [r["subsequence"] for r in d["rows"]] == ["all"]
    assert d["columns"] == ["original", "near", "ground_truth"] and d["reference"] == "ground_truth"
    assert d["rows"][0]["ranks"]["gt_distance"] == {"original": 2, "near": 1}  # the reference is not ranked
    assert d["vote"][0]["candidates"] == ["original", "near"]
    assert np.allclose(open_scene(flat).pose_set("selected").trajectory.T_world_from_x,
                       open_scene(flat).pose_set("near").trajectory.T_world_from_x)


def test_selected_combines_winners_per_subsequence(small_scene):
    from drivepose.bench.vote import build_selected

    scene = open_scene(small_scene)
    subs = {s.id: s for s in scene.subsequences()}
    ps = build_selected(scene, {"0000": "near", "0001": "far"}, "far")
    t = scene.pose_set("original").trajectory.timestamps_ns
    in0 = subs["0000"].contains(t)
    only1 = subs["0001"].contains(t) & ~in0  # the shared frame belongs to the first subsequence
    assert np.allclose(ps.trajectory.T_world_from_x[in0], scene.pose_set("near").trajectory.T_world_from_x[in0])
    assert np.allclose(ps.trajectory.T_world_from_x[only1], scene.pose_set("far").trajectory.T_world_from_x[only1])
    assert all(np.allclose(ps.extrinsics[s], scene.pose_set("far").extrinsics[s]) for s in scene.sensors)
    assert ps.metadata["subsequences"] == {"0000": "near", "0001": "far"}


def test_jobs_and_context_are_picklable_for_other_executors(bench_plugins, small_scene):
    ctx = JobContext(["gt_distance"], None, [], False)
    job = MetricJob("minimal", str(small_scene), "0000", "near", "gt_distance")
    assert ctx.metrics and ctx.scene(small_scene) is not None
    clone = pickle.loads(pickle.dumps(ctx))
    assert clone._scenes == {}
    assert clone._metrics["gt_distance"]._instance is None  # the prepared metric travels, not its instance
    from drivepose.bench.runner import run_metric_job

    (done_job, result), = SequentialExecutor().map(lambda j: run_metric_job(j, clone), [job])
    assert done_job == job and result.value == pytest.approx(0.01)


def test_workers_use_the_cache_key_the_bench_planned(bench_plugins, small_scene, tmp_path):
    from drivepose.bench.runner import run_metric_job

    config = tmp_path / "metrics.yaml"
    config.write_text("gt_distance: {scale: 1.0}\n")
    ctx = JobContext(["gt_distance"], config, [], False)
    planned = ctx.metrics["gt_distance"].config_hash  # the parent prepares the metrics once
    config.write_text("gt_distance: {scale: 2.0}\n")  # edited while the bench runs
    worker = pickle.loads(pickle.dumps(ctx))  # what a worker receives
    assert worker.metrics["gt_distance"].config_hash == planned
    assert worker.metrics["gt_distance"].config.scale == 1.0
    pose_hash = evaluation_runner.pose_set_hash(open_scene(small_scene).pose_set("near"))
    job = MetricJob("minimal", str(small_scene), "0000", "near", "gt_distance", planned, pose_hash)
    result = run_metric_job(job, worker)
    assert result.value == pytest.approx(0.01) and result.path.name == f"near-{planned}.json"
    # a worker whose metrics differ from the plan, or a pose set changed after planning, stops instead of storing
    fresh = JobContext(["gt_distance"], config, [], False)
    with pytest.raises(DriveposeError, match="config hash"):
        run_metric_job(job, fresh)
    stale = MetricJob("minimal", str(small_scene), "0000", "near", "gt_distance", planned, "0" * 16)
    with pytest.raises(DriveposeError, match="changed during the run"):
        run_metric_job(stale, worker)


def test_bench_jobs_carry_their_cache_keys(bench_plugins, small_scene, tmp_path, monkeypatch):
    import drivepose.bench.runner as runner

    seen = []
    real = runner.run_metric_job

    def spy(job, context):
        seen.append(job)
        return real(job, context)

    monkeypatch.setattr(runner, "run_metric_job", spy)
    doc = run_bench(spec_for(small_scene, tmp_path, metrics="gt_distance"))
    assert seen and all(j.config_hash == doc["metrics"]["gt_distance"]["config_hash"] for j in seen)
    scene = open_scene(small_scene)
    assert all(j.pose_set_hash == evaluation_runner.pose_set_hash(scene.pose_set(j.pose_set)) for j in seen)


def test_near_equal_candidates_are_too_close_to_call_and_the_rule_is_recorded(bench_plugins, small_scene, tmp_path,
                                                                              perturb):
    perturb(small_scene, "near2", 0.0101, seed=1)  # `near` made 1 % worse: within the metrics' noise
    doc = run_bench(spec_for(small_scene, tmp_path, poses="original,near,near2,far", metrics="gt_distance,closeness",
                             plots=False, select_rule="borda"))
    d = doc["datasets"][0]
    for v in d["vote"]:
        assert v["rule"] == "borda" and v["score_name"] == "rank sum"
        assert v["winner"] == "near" and v["too_close"] == ["near2"] and v["too_close_to_call"] is True
    sel = d["selection"]["small"]
    assert sel["rule"] == "borda" and sel["too_close_to_call"] == {"0000": ["near", "near2"],
                                                                   "0001": ["near", "near2"]}
    vote_md = (tmp_path / "out" / "vote.md").read_text()
    assert "Selection: rank sum (Borda)" in vote_md and "too close to call (near / near2)" in vote_md
    # far apart: a clear call
    doc = run_bench(spec_for(small_scene, tmp_path, poses="original,near,far", metrics="gt_distance,closeness",
                             plots=False, close_tolerance=0.005))
    assert all(v["too_close"] == [] for v in doc["datasets"][0]["vote"])
    assert doc["datasets"][0]["selection"]["small"]["too_close_to_call"] == {}
