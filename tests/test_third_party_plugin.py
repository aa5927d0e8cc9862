"""A third-party plugin package, built and installed like a user would, driven through the CLI.

The package (`drivepose-tpdemo`) lives in a temp dir, imports only drivepose's public API and registers an
optimizer (`shift_x`: moves the trajectory +1 cm along world x) and a metric (`mean_rig_speed`) through entry
points. It is installed with `pip install --no-deps --no-build-isolation --target SITE` and used in subprocesses
with `PYTHONPATH=SITE`. The second half checks the evaluation runner and `optimize` edge cases in process, with
plugins registered through `DRIVEPOSE_PLUGINS`.
"""
from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from drivepose import open_scene
from drivepose.cli.main import main
from drivepose.testing import minimal_scene

REPO = Path(__file__).resolve().parents[1]

PYPROJECT = """
[build-system]
requires = ["hatchling"]
build-backend = "hatchling.build"

[project]
name = "drivepose-tpdemo"
version = "0.3.1"
description = "demo third-party drivepose plugins"
dependencies = ["drivepose"]

[project.entry-points."drivepose.optimizers"]
shift_x = "tpdemo_plugins.shift:ShiftOptimizer"

[project.entry-points."drivepose.metrics"]
mean_rig_speed = "tpdemo_plugins.speed:MeanRigSpeed"

[tool.hatch.build.targets.wheel]
packages = ["tpdemo_plugins"]
"""

SHIFT = '''
"""Moves the whole trajectory along world x (a stand-in for a real optimizer)."""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import ClassVar

from drivepose.plugin_api import OptimizerResult


class ShiftOptimizer:
    """Shift the rig trajectory by dx_m along world x."""

    name: ClassVar[str] = "shift_x"

    @dataclass
    class Config:
        dx_m: float = 0.01  # shift along world x, metres
        device: str = "auto"

    def __init__(self, config: Config):
        self.config = config

    def run(self, scene, init, subsequences, workdir, progress):
        checkpoint = workdir / "checkpoint.json"
        resumed = checkpoint.exists()
        checkpoint.write_text(json.dumps({"step": 1}))
        if os.environ.get("TPDEMO_FAIL"):
            raise RuntimeError("simulated crash after the checkpoint")
        with progress.task("shifting", total=1) as task:
            pose_set = init.copy()
            pose_set.trajectory.T_world_from_x[:, 0, 3] += self.config.dx_m
            task.advance(1)
        return OptimizerResult(pose_set, {"dx_m": self.config.dx_m, "resumed": resumed,
                                          "device": self.config.device,
                                          "subsequences": [s.id for s in subsequences]})
'''

SPEED = '''
"""Mean speed of the rig over a subsequence."""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from drivepose.errors import MetricUnavailableError
from drivepose.plugin_api import MetricValue


class MeanRigSpeed:
    """Mean rig speed (m/s) between consecutive poses."""

    name: ClassVar[str] = "mean_rig_speed"
    unit: ClassVar[str] = "m/s"
    higher_is_better: ClassVar[bool] = False
    needs: ClassVar[tuple[str, ...]] = ()

    @dataclass
    class Config:
        min_frames: int = 2  # fewer poses than this: unavailable

    def __init__(self, config: Config):
        self.config = config

    def evaluate(self, scene, poses, subsequence, workdir, progress):
        t = poses.trajectory.timestamps_ns
        keep = subsequence.contains(t) if subsequence is not None else np.ones(len(t), bool)
        if keep.sum() < self.config.min_frames:
            raise MetricUnavailableError(f"only {int(keep.sum())} poses", "mean_rig_speed",
                                         "use a longer subsequence")
        p = poses.trajectory.positions[keep]
        v = np.linalg.norm(np.diff(p, axis=0), axis=1) / (np.diff(t[keep]) * 1e-9)
        return MetricValue(float(v.mean()), self.unit, {"poses": int(keep.sum())})
'''


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("thirdparty")
    pkg = root / "drivepose-tpdemo"
    (pkg / "tpdemo_plugins").mkdir(parents=True)
    (pkg / "pyproject.toml").write_text(PYPROJECT)
    (pkg / "tpdemo_plugins" / "__init__.py").write_text('"""Demo drivepose plugins."""\n')
    (pkg / "tpdemo_plugins" / "shift.py").write_text(SHIFT)
    (pkg / "tpdemo_plugins" / "speed.py").write_text(SPEED)
    site = root / "site"
    proc = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--no-index",
                           "--disable-pip-version-check", "-q", "--target", str(site), str(pkg)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert list(site.glob("drivepose_tpdemo-0.3.1.dist-info"))
    return site


@pytest.fixture
def scene(tmp_path) -> Path:
    return minimal_scene(tmp_path / "scene")


def cli(site: Path, *args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    environment = {k: v for k, v in os.environ.items() if k != "DRIVEPOSE_PLUGINS"}
    environment.update(PYTHONPATH=str(site), DRIVEPOSE_PROGRESS="never", **(env or {}))
    return subprocess.run([sys.executable, "-m", "drivepose.cli.main", *args], capture_output=True, text=True,
                          env=environment, cwd=REPO, timeout=120)


def tree_digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        h.update(str(p.relative_to(root)).encode())
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


def expected_speed(pose_set, subsequence) -> float:
    t = pose_set.trajectory.timestamps_ns
    keep = subsequence.contains(t)
    p = pose_set.trajectory.positions[keep]
    return float(np.mean(np.linalg.norm(np.diff(p, axis=0), axis=1) / (np.diff(t[keep]) * 1e-9)))


# --- installed package, through the CLI ---------------------------------------------------------------------
def test_installed_plugins_are_listed_and_shown(site):
    proc = cli(site, "plugins", "list", "--json")
    assert proc.returncode == 0, proc.stderr
    found = {(p["kind"], p["name"]): p for p in json.loads(proc.stdout)}
    for key, target in [(("optimizer", "shift_x"), "tpdemo_plugins.shift:ShiftOptimizer"),
                        (("metric", "mean_rig_speed"), "tpdemo_plugins.speed:MeanRigSpeed")]:
        assert found[key]["distribution"] == "drivepose-tpdemo" and found[key]["version"] == "0.3.1"
        assert found[key]["target"] == target and found[key]["source"] == "entry-point"
    proc = cli(site, "plugins", "show", "metric", "mean_rig_speed", "--json")
    doc = json.loads(proc.stdout)
    assert doc["unit"] == "m/s" and doc["higher_is_better"] is False
    assert doc["config"] == [{"name": "min_frames", "type": "int", "default": 2,
                              "help": "fewer poses than this: unavailable"}]


def test_optimize_then_evaluate(site, scene):
    original_digest = tree_digest(scene / "pose_sets" / "original")
    proc = cli(site, "optimize", str(scene), "--method", "shift_x", "--device", "cpu", "--json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["pose_set"] == "shift_x" and summary["subsequences"] == ["0000", "0001"]
    assert summary["changes"]["trajectory"]["mean_translation_m"] == pytest.approx(0.01)
    s = open_scene(scene)
    original, shifted = s.pose_set("original"), s.pose_set("shift_x")
    delta = shifted.trajectory.T_world_from_x - original.trajectory.T_world_from_x
    assert np.allclose(delta[:, 0, 3], 0.01) and np.allclose(delta[:, 1:3, 3], 0) and np.allclose(delta[:, :3, :3], 0)
    assert all(np.array_equal(shifted.extrinsics[k], original.extrinsics[k]) for k in original.extrinsics)
    assert shifted.metadata["method"] == "shift_x" and shifted.metadata["init"] == "original"
    import yaml

    saved = yaml.safe_load((scene / "runs" / "shift_x" / "config.yaml").read_text())
    assert saved["config"] == {"dx_m": 0.01, "device": "cpu"} and saved["method"] == "shift_x"
    assert "drivepose_version" in saved and "git_commit" in saved
    record = json.loads((scene / "runs" / "shift_x" / "record.json").read_text())
    assert record["record"]["device"] == "cpu" and record["wall_time_s"] >= 0 and record["drivepose_version"]
    assert record["plugin"]["distribution"] == "drivepose-tpdemo"

    proc = cli(site, "optimize", str(scene), "--method", "shift_x")
    assert proc.returncode == 1 and "exists" in proc.stderr and "--overwrite" in proc.stderr
    proc = cli(site, "optimize", str(scene), "--method", "shift_x", "--overwrite", "--set", "dx_m=0.02")
    assert proc.returncode == 0, proc.stderr
    assert "wrote pose set 'shift_x'" in proc.stdout
    shifted = open_scene(scene).pose_set("shift_x")
    assert np.allclose(shifted.trajectory.positions[:, 0] - original.trajectory.positions[:, 0], 0.02)
    assert tree_digest(scene / "pose_sets" / "original") == original_digest

    proc = cli(site, "evaluate", str(scene), "--poses", "original,shift_x", "--metrics", "mean_rig_speed", "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["metrics"]["mean_rig_speed"]["higher_is_better"] is False
    results = {(r["subsequence"], r["pose_set"]): r for r in doc["results"]}
    assert set(results) == {(sub, ps) for sub in ("0000", "0001") for ps in ("original", "shift_x")}
    for (sub, ps), r in results.items():
        assert r["value"] == pytest.approx(expected_speed(open_scene(scene).pose_set(ps), s.subsequence(sub)))
        assert r["cached"] is False and Path(r["path"]).is_file()
        assert Path(r["path"]).parent == scene / "results" / "mean_rig_speed" / sub
        assert Path(r["path"]).name.startswith(f"{ps}-")
    proc = cli(site, "evaluate", str(scene), "--poses", "original,shift_x", "--metrics", "mean_rig_speed", "--json")
    assert all(r["cached"] for r in json.loads(proc.stdout)["results"])  # rerun: nothing recomputed

    proc = cli(site, "evaluate", str(scene), "--poses", "original", "--metrics", "mean_rig_speed",
               "--set", "mean_rig_speed.min_frames=10")
    assert proc.returncode == 0, proc.stderr
    assert "n/a" in proc.stdout and "only 4 poses" in proc.stdout and "↓" in proc.stdout
    proc = cli(site, "evaluate", str(scene), "--poses", "original", "--metrics", "mean_rig_sped")
    assert proc.returncode == 1 and "did you mean 'mean_rig_speed'" in proc.stderr


def test_interrupted_optimize_resumes_and_divergence_is_refused(site, scene):
    proc = cli(site, "optimize", str(scene), "--method", "shift_x", "--out-poses", "try", env={"TPDEMO_FAIL": "1"})
    assert proc.returncode == 1 and "simulated crash" in proc.stderr
    assert "try" not in open_scene(scene).pose_sets()
    proc = cli(site, "optimize", str(scene), "--method", "shift_x", "--out-poses", "try", "--set", "dx_m=0.5")
    assert proc.returncode == 1 and "different config" in proc.stderr  # checkpoints of another config
    proc = cli(site, "optimize", str(scene), "--method", "shift_x", "--out-poses", "try")
    assert proc.returncode == 0, proc.stderr
    assert json.loads((scene / "runs" / "try" / "record.json").read_text())["record"]["resumed"] is True

    proc = cli(site, "optimize", str(scene), "--method", "shift_x", "--out-poses", "nan", "--set", "dx_m=.nan")
    assert proc.returncode == 1 and "non-finite" in proc.stderr and proc.stderr.count("\n") == 1
    assert "nan" not in open_scene(scene).pose_sets()


def test_conformance_kit_on_installed_plugins(site, tmp_path):
    code = textwrap.dedent(f"""
        from drivepose.testing import check_metric, check_optimizer, check_registered, minimal_scene
        scene = minimal_scene({str(tmp_path / "kit")!r})
        opt = check_registered("optimizer", "shift_x")
        result = check_optimizer(opt, scene, max_seconds=30)
        assert result.record["dx_m"] == 0.01
        met = check_registered("metric", "mean_rig_speed")
        value = check_metric(met, scene)
        assert abs(value.value - 5.0) < 1e-9, value
        print("conformance ok")
    """)
    env = {k: v for k, v in os.environ.items() if k != "DRIVEPOSE_PLUGINS"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={**env, "PYTHONPATH": str(site)})
    assert proc.returncode == 0, proc.stderr
    assert "conformance ok" in proc.stdout


# --- in process: the runner, the kit's failure messages, CLI edge cases -------------------------------------
LOCAL = '''
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar
import os

from drivepose.errors import MetricUnavailableError
from drivepose.plugin_api import MetricValue, OptimizerResult


@dataclass
class _Config:
    offset: float = 0.0


class Counting:
    """Counts calls in workdir; raises KeyboardInterrupt at call INTERRUPT_AT (env) to simulate Ctrl-C."""
    name = "counting"
    unit = ""
    higher_is_better = True
    needs = ()
    Config = _Config

    def __init__(self, config):
        self.config = config

    def evaluate(self, scene, poses, subsequence, workdir, progress):
        counter = Path(workdir) / "calls"
        calls = int(counter.read_text()) + 1 if counter.exists() else 1
        counter.write_text(str(calls))
        if os.environ.get("INTERRUPT_AT") == str(calls):
            raise KeyboardInterrupt
        x = float(poses.trajectory.positions[:, 0].sum()) + self.config.offset
        return MetricValue(x, "", {"subsequence": None if subsequence is None else subsequence.id})


class Unavailable(Counting):
    name = "unavailable"

    def evaluate(self, scene, poses, subsequence, workdir, progress):
        raise MetricUnavailableError("needs 100 images", "metric unavailable", "convert a longer scene")


class Silent(Counting):
    name = "silent"

    def evaluate(self, scene, poses, subsequence, workdir, progress):
        return MetricValue(None)


class Needy(Counting):
    name = "needy"
    requires = {"nonexistent_pkg_for_metric": "extra_x"}


class NaNMetric(Counting):
    name = "nan_metric"

    def evaluate(self, scene, poses, subsequence, workdir, progress):
        return MetricValue(float("nan"))


class Mutating:
    name = "mutating"
    Config = _Config

    def __init__(self, config):
        self.config = config

    def run(self, scene, init, subsequences, workdir, progress):
        init.trajectory.T_world_from_x[:, 0, 3] += 1.0
        return OptimizerResult(init, {})


class Skewed(Mutating):
    name = "skewed"

    def run(self, scene, init, subsequences, workdir, progress):
        ps = init.copy()
        ps.trajectory.T_world_from_x[:, :3, :3] *= 1.01
        return OptimizerResult(ps, {})


class Partial(Mutating):
    name = "partial"

    def run(self, scene, init, subsequences, workdir, progress):
        from drivepose.model import PoseSet, Trajectory
        t = init.trajectory
        return OptimizerResult(PoseSet("x", init.reference_sensor, dict(init.extrinsics),
                                       Trajectory(t.timestamps_ns[:-1], t.T_world_from_x[:-1])), {})
'''


@pytest.fixture
def local_plugins(tmp_path, monkeypatch):
    mod_dir = tmp_path / "localmods"
    mod_dir.mkdir()
    (mod_dir / "dp_local_plugins.py").write_text(LOCAL)
    monkeypatch.syspath_prepend(str(mod_dir))
    sys.modules.pop("dp_local_plugins", None)
    entries = [f"metric:{n}=dp_local_plugins:{c}" for n, c in
               [("counting", "Counting"), ("unavailable", "Unavailable"), ("silent", "Silent"), ("needy", "Needy"),
                ("nan_metric", "NaNMetric")]]
    entries += ["optimizer:mutating=dp_local_plugins:Mutating", "optimizer:partial=dp_local_plugins:Partial",
                "optimizer:skewed=dp_local_plugins:Skewed"]
    monkeypatch.setenv("DRIVEPOSE_PLUGINS", ";".join(entries))
    yield sys.modules
    sys.modules.pop("dp_local_plugins", None)


def test_runner_records_reasons_caches_and_rescoring(local_plugins, scene, monkeypatch):
    from drivepose.evaluation.runner import prepare_metrics, run_evaluation

    s = open_scene(scene)
    metrics = prepare_metrics("counting,unavailable,silent,needy")
    ev = run_evaluation(s, "original,ground_truth", metrics, "0001")
    assert ev.subsequences == ["0001"] and len(ev.results) == 8
    assert ev.value("0001", "original", "counting") == pytest.approx(
        s.pose_set("original").trajectory.positions[:, 0].sum())
    unavailable = ev.result("0001", "original", "unavailable")
    assert unavailable.value is None and "needs 100 images" in unavailable.reason and unavailable.path.is_file()
    assert ev.result("0001", "original", "silent").reason == "the metric returned no value"
    needy = ev.result("0001", "original", "needy")
    assert "pip install" in needy.reason and "nonexistent_pkg_for_metric" in needy.reason and needy.path is None
    # rerun: all stored results reused, nothing recomputed
    again = run_evaluation(open_scene(scene), "original,ground_truth", prepare_metrics("counting,unavailable"), "0001")
    assert all(r.cached for r in again.results)
    # a new config or new pose-set content (same name) is scored again
    changed = run_evaluation(s, "original", prepare_metrics("counting", overrides=["counting.offset=1"]), "0001")
    assert not changed.results[0].cached
    ps = s.pose_set("ground_truth").copy(name="candidate")
    s.write_pose_set(ps)
    first = run_evaluation(open_scene(scene), "candidate", prepare_metrics("counting"), "0001").results[0]
    ps.trajectory.T_world_from_x[:, 0, 3] += 0.5
    s.write_pose_set(ps, overwrite=True)
    second = run_evaluation(open_scene(scene), "candidate", prepare_metrics("counting"), "0001").results[0]
    assert not second.cached and second.value == pytest.approx(first.value + 0.5 * 6)
    forced = run_evaluation(open_scene(scene), "candidate", prepare_metrics("counting"), "0001", force=True)
    assert not forced.results[0].cached


def test_runner_resumes_after_interruption_and_whole_scene(local_plugins, tmp_path, monkeypatch):
    from drivepose.evaluation.runner import prepare_metrics, run_evaluation

    scene = minimal_scene(tmp_path / "flat", subsequences=False)
    monkeypatch.setenv("INTERRUPT_AT", "2")
    with pytest.raises(KeyboardInterrupt):
        run_evaluation(open_scene(scene), "all", prepare_metrics("counting"))
    monkeypatch.delenv("INTERRUPT_AT")
    ev = run_evaluation(open_scene(scene), "all", prepare_metrics("counting"))
    assert ev.subsequences == ["all"] and [r.cached for r in ev.results] == [True, False]
    assert ev.results[1].details == {"subsequence": None}  # the whole scene: subsequence=None
    assert (scene / "results" / "counting" / "all").is_dir()
    assert (scene / "cache" / "metrics" / "counting" / "calls").read_text() == "3"


def test_evaluate_cli_errors(local_plugins, scene, capsys):
    assert main(["evaluate", str(scene), "--poses", "original", "--metrics", "nan_metric"]) == 1
    assert "non-finite value" in capsys.readouterr().err
    assert main(["evaluate", str(scene), "--poses", "orignal", "--metrics", "counting"]) == 1
    assert "did you mean 'original'" in capsys.readouterr().err
    assert main(["evaluate", str(scene), "--poses", "original", "--metrics", "counting", "--set", "silent.x=1"]) == 1
    assert "not being evaluated" in capsys.readouterr().err
    assert main(["evaluate", str(scene), "--poses", "original", "--metrics", "counting", "--subsequences", "9"]) == 1
    assert "no subsequence '9'" in capsys.readouterr().err
    config = scene.parent / "metrics.yaml"
    config.write_text("counting:\n  offset: 2\n")
    assert main(["evaluate", str(scene), "--poses", "original", "--metrics", "counting", "--config", str(config),
                 "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert len(doc["results"]) == 2 and all(r["value"] is not None for r in doc["results"])
    assert main(["evaluate", str(scene)]) == 2  # --poses is required: usage error


def test_optimize_cli_edge_cases_and_kit_messages(local_plugins, scene, capsys):
    from drivepose.plugins import load_plugin
    from drivepose.testing import check_metric, check_optimizer

    assert main(["optimize", str(scene), "--method", "mutating", "--stage", "rgb"]) == 2
    assert main(["optimize", str(scene), "--method", "mutating", "--out-poses", "original"]) == 1
    assert "protected" in capsys.readouterr().err
    assert main(["optimize", str(scene), "--method", "mutating", "--out-poses", "a/b"]) == 2
    assert main(["optimize", str(scene), "--method", "partial"]) == 1
    assert "does not cover" in capsys.readouterr().err
    assert main(["optimize", str(scene), "--method", "skewed"]) == 1
    assert "not rigid" in capsys.readouterr().err and "skewed" not in open_scene(scene).pose_sets()
    assert main(["optimize", str(scene), "--method", "mutatin"]) == 1
    assert "did you mean 'mutating'" in capsys.readouterr().err
    assert main(["optimize", str(scene), "--method", "mutating", "--subsequences", "0000", "--device", "cuda"]) == 0
    captured = capsys.readouterr()
    assert "no device option" in captured.err and "wrote pose set 'mutating'" in captured.out
    with pytest.raises(AssertionError, match="modified the init trajectory in place"):
        check_optimizer(load_plugin("optimizer", "mutating"), scene)
    with pytest.raises(AssertionError, match="must cover every original timestamp"):
        check_optimizer(load_plugin("optimizer", "partial"), scene)
    with pytest.raises(AssertionError, match="value is nan"):
        check_metric(load_plugin("metric", "nan_metric"), scene)
    assert check_metric(load_plugin("metric", "unavailable"), scene).reason


def test_kit_and_runner_on_the_synthetic_tiny_scene(site, tiny_scene, monkeypatch):
    """The same plugins on drivepose's own tiny synthetic scene (skipped while the synthetic adapter is absent)."""
    pytest.importorskip("drivepose_adapters.synthetic")
    from drivepose.evaluation.runner import prepare_metrics, run_evaluation
    from drivepose.testing import check_metric, check_optimizer, check_registered

    monkeypatch.delenv("DRIVEPOSE_PLUGINS", raising=False)
    monkeypatch.syspath_prepend(str(site))
    try:
        check_optimizer(check_registered("optimizer", "shift_x"), tiny_scene, max_seconds=30)
        assert check_metric(check_registered("metric", "mean_rig_speed"), tiny_scene).value > 0
        s = open_scene(tiny_scene)
        ev = run_evaluation(s, "original,ground_truth", prepare_metrics("mean_rig_speed"), "all")
        assert ev.subsequences == [x.id for x in s.subsequences()] or ev.subsequences == ["all"]
        assert all(r.value is not None and r.value > 0 for r in ev.results)
    finally:
        for name in [m for m in sys.modules if m.startswith("tpdemo_plugins")]:
            del sys.modules[name]
