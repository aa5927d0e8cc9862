"""Fixtures of the bench and executor tests: cheap metrics, an optimizer and an adapter registered through
`DRIVEPOSE_PLUGINS`, and scenes with derived pose sets (ground truth perturbed by known amounts).

tests/conftest.py loads them for every test module (`pytest_plugins`)."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from drivepose import open_scene
from drivepose.geometry import se3

LOCAL = '''
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivepose.errors import MetricUnavailableError
from drivepose.plugin_api import MetricValue, OptimizerResult


@dataclass
class _Config:
    scale: float = 1.0


def _count(workdir, name):
    # one appended line per call: safe when several worker processes count at once
    with open(Path(workdir) / f"calls-{name}", "a") as counter:
        counter.write("1\\n")


class GtDistance:
    """Mean rig position distance to `ground_truth` over the subsequence (a proxy that follows the truth)."""
    name = "gt_distance"
    unit = "m"
    higher_is_better = False
    needs = ()
    Config = _Config

    def __init__(self, config):
        self.config = config

    def evaluate(self, scene, poses, subsequence, workdir, progress):
        _count(workdir, self.name)
        t = scene.pose_set("original").trajectory.timestamps_ns
        if subsequence is not None:
            t = t[subsequence.contains(t)]
        a = poses.T_world_from_rig(t, outside="clamp")[:, :3, 3]
        b = scene.pose_set("ground_truth").T_world_from_rig(t, outside="clamp")[:, :3, 3]
        return MetricValue(self.config.scale * float(np.linalg.norm(a - b, axis=1).mean()), "m")


class Closeness(GtDistance):
    """Higher is better: 1 / (1 + 100 x gt_distance)."""
    name = "closeness"
    unit = ""
    higher_is_better = True

    def evaluate(self, scene, poses, subsequence, workdir, progress):
        d = super().evaluate(scene, poses, subsequence, workdir, progress).value
        return MetricValue(1.0 / (1.0 + 100.0 * d))


class Picky(GtDistance):
    """Cannot run on pose sets whose name starts with 'far'; otherwise the (inverted) x extent: a bad proxy."""
    name = "picky"
    unit = ""
    higher_is_better = True

    def evaluate(self, scene, poses, subsequence, workdir, progress):
        _count(workdir, self.name)
        if os.environ.get("DP_BENCH_BOOM") == poses.name:  # a plain error, wherever it runs (executor tests)
            raise RuntimeError(f"boom on {poses.name}")
        if poses.name.startswith("far"):
            raise MetricUnavailableError("too few points", "picky")
        return MetricValue(float(poses.trajectory.positions[:, 0].mean()))


@dataclass
class _ShiftConfig:
    dx_m: float = 0.03


class Shift:
    """Moves the init trajectory along world x by dx_m (a stand-in optimizer)."""
    name = "shift"
    Config = _ShiftConfig
    runs = 0

    def __init__(self, config):
        self.config = config

    def run(self, scene, init, subsequences, workdir, progress):
        with open(Path(workdir).parent / "shift-runs", "a") as counter:
            counter.write("1\\n")
        ps = init.copy()
        with progress.task("shifting", total=2) as task:
            ps.trajectory.T_world_from_x[:, 0, 3] += self.config.dx_m
            task.advance(2, dx_m=self.config.dx_m)
        return OptimizerResult(ps, {"dx_m": self.config.dx_m})


@dataclass
class _AdapterConfig:
    frames: int = 6


class MinimalAdapter:
    """Writes `drivepose.testing.minimal_scene` scenes named by their seed ('seed0', 'seed1')."""
    name = "minimal"
    Config = _AdapterConfig

    def __init__(self, config):
        self.config = config

    def scenes(self, source):
        return ["seed0", "seed1"]

    def convert(self, source, scene, out, progress):
        from drivepose.testing import minimal_scene
        return minimal_scene(out, frames=self.config.frames, seed=int(scene[4:]))
'''

ENTRIES = ["metric:gt_distance=dp_bench_plugins:GtDistance", "metric:closeness=dp_bench_plugins:Closeness",
           "metric:picky=dp_bench_plugins:Picky", "optimizer:shift=dp_bench_plugins:Shift",
           "adapter:minimal=dp_bench_plugins:MinimalAdapter"]


@pytest.fixture
def bench_plugins(tmp_path, monkeypatch):
    """Cheap metrics (gt_distance, closeness, picky), optimizer `shift` and adapter `minimal` through
    DRIVEPOSE_PLUGINS; the built-in plugins stay available."""
    mod_dir = tmp_path / "benchmods"
    mod_dir.mkdir()
    (mod_dir / "dp_bench_plugins.py").write_text(LOCAL)
    monkeypatch.syspath_prepend(str(mod_dir))
    sys.modules.pop("dp_bench_plugins", None)
    monkeypatch.setenv("DRIVEPOSE_PLUGINS", ";".join(ENTRIES))
    yield
    sys.modules.pop("dp_bench_plugins", None)


def add_perturbed(scene_path: Path, name: str, translation_m: float, extrinsic_deg: float = 0.0,
                  seed: int = 0) -> None:
    """Pose set `name`: ground truth with every rig pose moved by `translation_m` along a fixed random direction
    and every camera extrinsic rotated by `extrinsic_deg`."""
    scene = open_scene(scene_path)
    gt = scene.pose_set("ground_truth")
    rng = np.random.default_rng(seed)
    ps = gt.copy(name=name, method=f"test perturbation {translation_m} m")
    direction = rng.normal(size=3)
    ps.trajectory.T_world_from_x[:, :3, 3] += translation_m * direction / np.linalg.norm(direction)
    for sensor in scene.cameras():
        if extrinsic_deg:
            ps.extrinsics[sensor] = ps.extrinsics[sensor] @ se3.random_perturbation(rng, extrinsic_deg, 0.0)
    scene.write_pose_set(ps)


@pytest.fixture
def small_scene(tmp_path) -> Path:
    """`drivepose.testing.minimal_scene` (subsequences 0000, 0001) + pose sets `near` (1 cm off ground truth) and
    `far` (5 cm off)."""
    from drivepose.testing import minimal_scene

    path = minimal_scene(tmp_path / "small")
    add_perturbed(path, "near", 0.01, seed=1)
    add_perturbed(path, "far", 0.05, seed=2)
    return path


@pytest.fixture
def perturb():
    """`add_perturbed(scene_path, name, translation_m, extrinsic_deg=0, seed=0)` for tests."""
    return add_perturbed
