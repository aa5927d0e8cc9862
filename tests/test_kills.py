"""Nothing is lost under kills: `convert`, `optimize` and `bench` killed with SIGKILL at random moments, then rerun.

Each command is first run once uninterrupted (the reference, and the measure of its duration D). Then a chain of
runs on one output is killed at `KILLS` moments drawn with a fixed seed in (0, D): each run after the first is a
rerun over what the killed one left. After every kill the output is either absent or complete and equal to the
reference, and every cache entry loads; a run that ends before its kill moment must succeed; a last rerun finishes
and equals the reference. The whole process group is killed (`bench` runs its jobs in worker processes).

Cheapest real configurations: the `tiny` synthetic scene, `kiss-icp`, and `bench` with `reprojection,p2m` (SIFT
features, matches, triangulation and mesh caches) on two pose sets. `DRIVEPOSE_TEST_KILLS` sets the number of kill
moments per command (default 10).
"""
from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from drivepose import open_scene

REPO = Path(__file__).resolve().parents[1]
KILLS = int(os.environ.get("DRIVEPOSE_TEST_KILLS", "10"))
CONVERT = ["convert", "synthetic", "--preset", "tiny", "--seed", "0"]
BENCH = ["--poses", "original,kiss-icp", "--metrics", "reprojection,p2m", "--no-plots"]

pytestmark = pytest.mark.slow


def _env() -> dict[str, str]:
    paths = [str(REPO / p) for p in (".", "adapters", "optimizers", "metrics")]
    return {**os.environ, "DRIVEPOSE_PROGRESS": "never",
            "PYTHONPATH": os.pathsep.join(paths + [os.environ.get("PYTHONPATH", "")])}


def _argv(args: list[str]) -> list[str]:
    return [sys.executable, "-m", "drivepose.cli.main", *args]


def _run(args: list[str], log: Path) -> float:
    """Run to completion (must succeed); its wall time."""
    started = time.perf_counter()
    with open(log, "wb") as out:
        rc = subprocess.run(_argv(args), stdout=out, stderr=subprocess.STDOUT, env=_env(), timeout=300).returncode
    assert rc == 0, log.read_text()
    return time.perf_counter() - started


def _killed(args: list[str], at_s: float, log: Path) -> bool:
    """Start the command in its own session and SIGKILL its process group `at_s` seconds in. True if killed; a run
    that ends first must have succeeded."""
    with open(log, "wb") as out:
        proc = subprocess.Popen(_argv(args), stdout=out, stderr=subprocess.STDOUT, env=_env(),
                                start_new_session=True)
        try:
            rc = proc.wait(timeout=at_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            _reap(proc.pid)
            return True
    _reap(proc.pid)
    assert rc == 0, f"run ended by itself with {rc} before its kill at {at_s:.2f} s:\n{log.read_text()}"
    return False


def _reap(pgid: int) -> None:
    """Wait until no process of the group is left (orphaned workers die with the group's SIGKILL)."""
    for _ in range(200):
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)


def _moments(duration_s: float, seed: int) -> list[float]:
    rng = random.Random(seed)
    return [rng.uniform(0.02, 1.0) * duration_s for _ in range(KILLS)]


def _tree(root: Path) -> dict[str, str]:
    """sha256 of every file under `root`, by relative path; hidden entries (temporary siblings) left out."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root)
        if p.is_file() and not any(part.startswith(".") for part in rel.parts):
            out[str(rel)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _same_pose_set(a, b) -> None:
    assert sorted(a.extrinsics) == sorted(b.extrinsics)
    for s in a.extrinsics:
        np.testing.assert_allclose(a.extrinsics[s], b.extrinsics[s], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(a.trajectory.timestamps_ns, b.trajectory.timestamps_ns)
    np.testing.assert_allclose(a.trajectory.T_world_from_x, b.trajectory.T_world_from_x, rtol=0, atol=1e-9)


def _check_cache_entries(scene: Path) -> int:
    """Every stored metric result and cache entry loads: JSON parses, arrays load, databases pass SQLite's check.
    Hidden files (locks, temporary files) are never read as entries. Returns how many entries were checked."""
    n = 0
    for root in (scene / "results", scene / "cache"):
        for p in sorted(root.rglob("*")) if root.is_dir() else []:
            if not p.is_file() or any(part.startswith(".") for part in p.relative_to(scene).parts):
                continue
            if p.suffix == ".json":
                json.loads(p.read_text())
            elif p.suffix in (".npz", ".npy"):
                with np.load(p, allow_pickle=False) as data:
                    for key in getattr(data, "files", []):
                        data[key]
            elif p.suffix == ".db":
                with sqlite3.connect(f"file:{p}?mode=ro", uri=True) as db:
                    assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok", p
            n += 1
    return n


def _board(bench_out: Path) -> dict:
    """What a bench decides: per-row and mean metric values, the vote winners and the selection."""
    doc = json.loads((bench_out / "leaderboard.json").read_text())
    (d,) = doc["datasets"]
    return {"rows": [(r["label"], r["values"]) for r in d["rows"]], "mean": d["mean"]["values"],
            "winners": [(v["subsequence"], v["winner"]) for v in d["vote"]],
            "selection": {k: v["subsequences"] for k, v in d["selection"].items()}}


# --- references: each command once, uninterrupted --------------------------------------------------------------

@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("kills")


@pytest.fixture(scope="module")
def converted(work) -> tuple[Path, float]:
    out = work / "reference" / "tiny"
    return out, _run([*CONVERT, "--out", str(out)], work / "convert.log")


@pytest.fixture(scope="module")
def optimized(work, converted) -> tuple[Path, float]:
    scene = work / "optimized" / "tiny"
    shutil.copytree(converted[0], scene)
    return scene, _run(["optimize", str(scene), "--method", "kiss-icp"], work / "optimize.log")


@pytest.fixture(scope="module")
def benched(work, optimized) -> tuple[Path, float]:
    scene = work / "benched" / "tiny"
    shutil.copytree(optimized[0], scene)
    return scene, _run(["bench", str(scene), *BENCH], work / "bench.log")


# --- the kill chains --------------------------------------------------------------------------------------------

def test_convert_killed_then_rerun_gives_the_same_scene(work, converted):
    reference, duration = converted
    expected = _tree(reference)
    out = work / "convert-killed" / "tiny"
    killed = 0
    for i, at in enumerate(_moments(duration, seed=1)):
        # A rerun over a complete scene needs --overwrite (and must keep the old one intact until the swap).
        args = [*CONVERT, "--out", str(out)] + (["--overwrite"] if out.exists() else [])
        killed += _killed(args, at, work / f"convert-{i}.log")
        if out.exists():
            open_scene(out)
            assert _tree(out) == expected, f"scene after the kill at {at:.2f} s differs"
    if out.exists():
        _run([*CONVERT, "--out", str(out), "--overwrite"], work / "convert-last.log")
    else:
        _run([*CONVERT, "--out", str(out)], work / "convert-last.log")
    open_scene(out)
    assert _tree(out) == expected
    assert killed >= KILLS // 2  # most runs were really interrupted


def test_optimize_killed_then_rerun_gives_the_same_pose_set(work, converted, optimized):
    reference = open_scene(optimized[0]).pose_set("kiss-icp")
    scene = work / "optimize-killed" / "tiny"
    shutil.copytree(converted[0], scene)

    def args() -> list[str]:
        done = "kiss-icp" in open_scene(scene).pose_sets()
        return ["optimize", str(scene), "--method", "kiss-icp"] + (["--overwrite"] if done else [])

    killed = 0
    for i, at in enumerate(_moments(optimized[1], seed=2)):
        killed += _killed(args(), at, work / f"optimize-{i}.log")
        s = open_scene(scene)
        if "kiss-icp" in s.pose_sets():  # the killed run had finished: its record is there too
            _same_pose_set(s.pose_set("kiss-icp"), reference)
            assert (scene / "runs" / "kiss-icp" / "record.json").is_file()
    _run(args(), work / "optimize-last.log")
    _same_pose_set(open_scene(scene).pose_set("kiss-icp"), reference)
    assert (scene / "runs" / "kiss-icp" / "record.json").is_file()
    assert killed >= KILLS // 2


def test_bench_killed_then_rerun_gives_the_same_leaderboard(work, optimized, benched):
    expected = _board(benched[0] / "bench")
    scene = work / "bench-killed" / "tiny"
    shutil.copytree(optimized[0], scene)
    args = ["bench", str(scene), *BENCH]
    killed = 0
    for i, at in enumerate(_moments(benched[1], seed=3)):
        killed += _killed(args, at, work / f"bench-{i}.log")
        _check_cache_entries(scene)
        if (scene / "bench" / "leaderboard.json").is_file():
            assert _board(scene / "bench") == expected
    _run(args, work / "bench-last.log")
    assert _check_cache_entries(scene) > 0
    assert _board(scene / "bench") == expected
    assert killed >= KILLS // 2
    _same_pose_set(open_scene(scene).pose_set("selected"), open_scene(benched[0]).pose_set("selected"))


def test_two_benches_at_once_on_one_scene_agree(work, optimized, benched):
    expected = _board(benched[0] / "bench")
    scene = work / "bench-twice" / "tiny"
    shutil.copytree(optimized[0], scene)
    procs = []
    for name in ("a", "b"):
        log = open(work / f"bench-{name}.log", "wb")
        procs.append((subprocess.Popen(_argv(["bench", str(scene), *BENCH, "--out", str(work / f"out-{name}")]),
                                       stdout=log, stderr=subprocess.STDOUT, env=_env()), log))
    for proc, log in procs:
        assert proc.wait(timeout=300) == 0, Path(log.name).read_text()
        log.close()
    assert _board(work / "out-a") == expected
    assert _board(work / "out-b") == expected
    _check_cache_entries(scene)
