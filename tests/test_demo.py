"""`drivepose demo --quick` end to end on the tiny synthetic scene, with the test suite's smaller budget
(`DRIVEPOSE_DEMO_BUDGET=test`): every optimizer plugin that loads joins, one with a missing dependency and one
that fails are skipped with notes, every metric runs, the files are written, and the rerun computes nothing."""
from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest

from drivepose.cli.main import main

FAKES = '''
from dataclasses import dataclass


@dataclass
class _Config:
    iterations: int = 10_000


class NeedsMissing:
    """Declares an optional dependency that is not installed."""
    name = "needs-missing"
    Config = _Config
    requires = {"drivepose_not_installed_xyz": "nope"}

    def __init__(self, config):
        self.config = config

    def run(self, scene, init, subsequences, workdir, progress):
        raise AssertionError("must not run")


class Broken(NeedsMissing):
    """Fails inside `run` (in a worker process)."""
    name = "broken"
    requires = {}
    demo_overrides = {"quick": ["iterations=12"]}  # `test` falls back to `quick`

    def run(self, scene, init, subsequences, workdir, progress):
        assert self.config.iterations == 12, "the demo's test budget reaches the plugin's config"
        raise RuntimeError("this optimizer is still being written")
'''


@pytest.mark.slow
def test_demo_quick_end_to_end(tiny_scene_master, tmp_path, monkeypatch, capsys):
    for module in ("pycolmap", "open3d", "kiss_icp", "matplotlib", "torch"):
        pytest.importorskip(module)
    from drivepose.plugins import plugin_names

    mods = tmp_path / "mods"
    mods.mkdir()
    (mods / "dp_demo_fakes.py").write_text(FAKES)
    monkeypatch.syspath_prepend(str(mods))  # spawned workers get this process's sys.path
    sys.modules.pop("dp_demo_fakes", None)
    monkeypatch.setenv("DRIVEPOSE_PLUGINS", "optimizer:needs-missing=dp_demo_fakes:NeedsMissing;"
                                            "optimizer:broken=dp_demo_fakes:Broken")
    monkeypatch.setenv("DRIVEPOSE_DEMO_BUDGET", "test")
    out = tmp_path / "demo"
    # the demo reuses a scene that exists: start from the session's tiny scene instead of generating it again
    shutil.copytree(tiny_scene_master, out / "scenes" / "synthetic-tiny-seed0", symlinks=True)

    assert main(["demo", "--quick", "--out", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    demo = doc["demo"]
    assert demo["budget"] == "test" and demo["preset"] == "tiny"
    skipped = {s["optimizer"]: s["reason"] for s in demo["skipped"]}
    assert "missing optional dependency" in skipped["needs-missing"]
    assert "drivepose_not_installed_xyz" in skipped["needs-missing"]
    assert "still being written" in skipped["broken"]
    built_in = [n for n in plugin_names("optimizer") if n not in skipped]
    assert {"moisst", "kiss-icp"} <= set(built_in)  # discovered, not listed by the demo
    assert doc["pose_sets"] == ["original"] + built_in and doc["stats"]["optimizers_reused"] == len(built_in)
    assert demo["optimizers"]["moisst"]["overrides"][0] == "calibration.iterations=12"
    # the metric batches of original and ground truth ran beside the optimizers; the bench found them stored
    assert demo["timings"]["metric_batches_beside"] == 2
    assert doc["stats"]["cached"] >= 2 * len(plugin_names("metric"))
    d = doc["datasets"][0]
    assert set(plugin_names("metric")) <= set(d["metrics"])  # every metric plugin is a column ...
    assert {"true_error", "extrinsic_rotation_deg"} <= set(d["metrics"])  # ... with the true errors
    for m in ("reprojection", "p2m", "psnr"):
        assert all(v is not None for v in d["rows"][0]["values"][m].values()), (m, d["rows"][0]["reasons"])
    assert d["vote"] and d["selection"] and d["ground_truth"]["vote_accuracy"]["total"] >= 1
    for name in ("leaderboard.md", "leaderboard.csv", "leaderboard.json", "vote.md", "selection.json", "demo.json"):
        assert (out / name).stat().st_size > 0, name
    assert any(Path(p).name.startswith("trajectory-") for p in doc["plots"]["written"])
    assert json.loads((out / "demo.json").read_text())["budget"] == "test"

    # resumable: the rerun reuses the scene, every pose set and every metric result; the summary says where
    assert main(["demo", "--quick", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "True errors" in text and "selection (spread rule" in text and "0 metric results computed" in text
    assert f"leaderboard: {out / 'leaderboard.md'}" in text and "skipped optimizer broken" in text


def test_demo_budget_variable_is_checked(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("DRIVEPOSE_DEMO_BUDGET", "huge")
    assert main(["demo", "--out", str(tmp_path / "d")]) == 1
    assert "unknown demo budget 'huge'" in capsys.readouterr().err


def test_demo_overrides_come_from_each_plugin():
    """Each plugin class states its demo budgets (`demo_overrides`); `test` falls back to `quick`; a plugin without
    the hook runs with its defaults; the built-ins' options are keys of their own configs."""
    from drivepose.cli.demo import demo_overrides
    from drivepose.config import build_config, parse_override
    from drivepose.plugins import load_plugin, plugin_names

    class Plain:
        pass

    class Own:
        demo_overrides = {"full": ["iterations=9"], "quick": ["iterations=3"]}

    assert demo_overrides(Plain, "full") == []
    assert demo_overrides(Own, "test") == ["iterations=3"] and demo_overrides(Own, "full") == ["iterations=9"]
    for kind in ("optimizer", "metric"):
        for name in plugin_names(kind):
            cls = load_plugin(kind, name, requirements=False)
            for budget in ("full", "quick", "test"):
                overrides = demo_overrides(cls, budget)
                for o in overrides:
                    parse_override(o)
                build_config(cls.Config, {}, overrides)  # every key exists in the plugin's config
    assert demo_overrides(load_plugin("optimizer", "moisst"), "full")[0] == "calibration.iterations=200"
