"""`drivepose bench` end to end: the tiny synthetic scene with the real metrics and kiss-icp, a benchmark file with
an adapter dataset, plots, `--json`, and `drivepose export --poses selected`."""
from __future__ import annotations

import json
import textwrap
from pathlib import Path

import pytest

from drivepose import open_scene
from drivepose.cli.main import main


def test_bench_cli_json_on_tiny_synthetic_scene(tiny_scene, perturb, tmp_path, capsys, monkeypatch):
    """Pose sets: original, kiss-icp (run by the bench), ground truth + 5 cm (derived); ground_truth is the
    reference. Metrics: reprojection, p2m, prec (a few seconds on the tiny scene)."""
    pytest.importorskip("pycolmap")
    pytest.importorskip("open3d")
    pytest.importorskip("kiss_icp")
    pytest.importorskip("matplotlib")
    monkeypatch.delenv("DRIVEPOSE_PLUGINS", raising=False)
    perturb(tiny_scene, "gt-5cm", 0.05, extrinsic_deg=0.5, seed=3)
    args = ["bench", str(tiny_scene), "--poses", "original,kiss-icp,gt-5cm", "--optimizer-set",
            "kiss-icp.anchor=smooth", "--optimizer-set", "kiss-icp.anchor_window_s=0.1",
            "--optimizer-set", "kiss-icp.threads=1", "--metrics", "reprojection,p2m,prec", "--json"]
    assert main(args) == 0
    captured = capsys.readouterr()
    doc = json.loads(captured.out)  # exactly one JSON document on stdout
    assert doc["pose_sets"] == ["original", "kiss-icp", "gt-5cm"] and doc["reference"] == "ground_truth"
    assert doc["stats"]["optimizers_run"] == 1 and doc["stats"]["computed"] == doc["stats"]["metric_jobs"] == 24
    d = doc["datasets"][0]
    assert d["name"] == "synthetic" and len(d["rows"]) == 2
    for row in d["rows"]:
        for m in ("reprojection", "p2m", "prec"):
            assert all(v is not None for v in row["values"][m].values()), (m, row["reasons"])
        # the derived pose set is much closer to the truth than original's 2 deg / 20 cm extrinsic error
        assert row["values"]["true_error"]["gt-5cm"] < row["values"]["true_error"]["original"]
    gt = d["ground_truth"]
    assert set(gt["correlation"]) == {"reprojection", "p2m", "prec"}
    for c in gt["correlation"].values():
        assert c["n"] == 8 and c["rho"] is not None and -1 <= c["rho"] <= 1
    assert gt["vote_accuracy"]["total"] == 2
    for v in d["vote"]:
        assert v["winner"] in ("original", "kiss-icp", "gt-5cm") and v["truly_best"] == "gt-5cm"
    counts = d["improved"]["p2m"]["gt-5cm"]
    assert counts["compared"] == 2 and counts["improved"] + counts["regressed"] + counts["equal"] == 2
    # plots written and non-empty PNGs
    plots = [Path(p) for p in doc["plots"]["written"]]
    names = {p.name for p in plots}
    assert {"change-reprojection.png", "change-p2m.png", "change-prec.png", "change-true_error.png"} <= names
    assert any(n.startswith("trajectory-") for n in names)
    for p in plots:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000
    out = tiny_scene / "bench"  # the default output folder
    assert Path(doc["files"]["leaderboard_md"]) == out / "leaderboard.md"
    md = (out / "leaderboard.md").read_text()
    assert "**" in md and "<u>" in md and "improved over `original`" in md
    # the rerun computes nothing and redraws nothing; `selected` exports
    assert main(args) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["stats"]["computed"] == 0 and again["stats"]["optimizers_run"] == 0
    assert again["plots"]["reused"] is True
    assert "selected" in open_scene(tiny_scene).pose_sets()
    assert main(["export", str(tiny_scene), "--poses", "selected", "--format", "tum", "--out",
                 str(tmp_path / "tum"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["pose_set"] == "selected" and Path(summary["path"]).stat().st_size > 0
    # human output: rich tables on stdout
    assert main(args[:-1]) == 0
    text = capsys.readouterr().out
    assert "reprojection" in text and "improved over original" in text and "0 computed" in text


def test_bench_file_with_adapter_dataset_and_cli_overrides(bench_plugins, small_scene, tmp_path, capsys):
    bench_file = tmp_path / "demo.yaml"
    bench_file.write_text(textwrap.dedent(f"""
        name: demo
        datasets:
          - name: made
            adapter: minimal
            config: {{frames: 8}}
          - name: mine
            scenes: [{small_scene}]
        poses: [original]
        optimizers:
          - method: shift
            name: shifted
            config: {{dx_m: 0.02}}
        metrics:
          gt_distance: {{scale: 1.0}}
          closeness: {{}}
        plots: false
    """))
    assert main(["bench", str(bench_file), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    out = tmp_path / "demo-bench"
    assert doc["out"] == str(out) and (out / "leaderboard.json").is_file()
    assert [d["name"] for d in doc["datasets"]] == ["made", "mine"]
    made = doc["datasets"][0]
    assert [s["name"] for s in made["scenes"]] == ["seed0", "seed1"]
    assert (out / "scenes" / "made" / "seed1" / "scene.json").is_file()  # converted into <out>/scenes/<dataset>
    assert doc["pose_sets"] == ["original", "shifted"] and doc["stats"]["optimizers_run"] == 3
    assert [r["dataset"] for r in doc["summary"]["rows"]] == ["made", "mine"]  # rows = datasets
    assert "## All datasets" in (out / "leaderboard.md").read_text()
    # rerun with CLI overrides: nothing converted, `shifted` reused, a new optimizer entry NAME=METHOD from --poses
    assert main(["bench", str(bench_file), "--poses", "original,shifted,shift2=shift", "--optimizer-set",
                 "shift2.dx_m=0.5", "--metrics", "gt_distance", "--out", str(tmp_path / "o2"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["out"] == str(tmp_path / "o2") and doc["pose_sets"] == ["original", "shifted", "shift2"]
    assert doc["stats"]["optimizers_run"] == 3 and doc["stats"]["optimizers_reused"] == 3
    assert doc["datasets"][1]["rows"][0]["values"]["gt_distance"]["shift2"] > 0.45
    assert main(["bench", str(bench_file), "--poses", "original,near"]) == 1  # `near` is only in one dataset
    assert "no pose set 'near'" in capsys.readouterr().err
    # errors: unknown key in the file, a file and scenes together
    bench_file.write_text("name: x\nscenes: [a]\nmetricz: all\n")
    assert main(["bench", str(bench_file)]) == 1
    assert "unknown config key 'metricz'" in capsys.readouterr().err
    assert main(["bench", str(bench_file), str(small_scene)]) == 2


def test_select_rule_and_close_tolerance_options(bench_plugins, small_scene, tmp_path, capsys):
    args = ["bench", str(small_scene), "--poses", "original,near,far", "--metrics", "gt_distance,closeness",
            "--no-plots", "--no-select", "--out", str(tmp_path / "o"), "--select-rule", "spread",
            "--close-tolerance", "0", "--json"]
    assert main(args) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["spec"]["select_rule"] == "spread" and doc["spec"]["close_tolerance"] == 0
    for v in doc["datasets"][0]["vote"]:
        assert v["rule"] == "spread" and v["winner"] == "near" and v["too_close"] == []
    assert main(args[:-1] + ["--select-rule", "best"]) == 2  # a usage error names the choices
    assert "'best' is not one of 'spread', 'majority', 'borda', 'family'" in capsys.readouterr().err
