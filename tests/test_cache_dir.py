"""`--cache-dir DIR` / `DRIVEPOSE_CACHE_DIR` of evaluate, bench and demo: caches and results go to
`DIR/<scene name>-<id>/`, the scene is only read, and a moved cache is reused as it is."""
from __future__ import annotations

import errno
import json
import os
import shutil
import stat
from pathlib import Path

import pytest
from click.testing import CliRunner

from drivepose.cli.main import cli
from drivepose.evaluation import store
from drivepose.evaluation.runner import metric_workdir

METRICS = "gt_distance,closeness"


def run_cli(*args: str, env: dict[str, str] | None = None, code: int = 0):
    result = CliRunner().invoke(cli, [str(a) for a in args], env=env)
    assert result.exit_code == code, result.output
    return result


def evaluate_json(scene: Path, *extra: str, env: dict[str, str] | None = None) -> dict:
    result = run_cli("evaluate", scene, "--poses", "original,near", "--metrics", METRICS, "--json", *extra, env=env)
    return json.loads(result.stdout)


def snapshot(root: Path) -> dict[str, tuple]:
    """Every path under `root` with its kind, size and modification time: any write shows."""
    out = {}
    for p in sorted([root, *root.rglob("*")]):
        st = os.lstat(p)
        out[str(p.relative_to(root))] = (stat.S_IFMT(st.st_mode), st.st_size, st.st_mtime_ns)
    return out


@pytest.fixture
def read_only(small_scene):
    """`small_scene` with every write permission removed (chmod -R a-w), restored afterwards."""
    paths = [small_scene, *small_scene.rglob("*")]
    modes = {p: stat.S_IMODE(os.lstat(p).st_mode) for p in paths if not p.is_symlink()}
    for p, m in modes.items():
        os.chmod(p, m & ~0o222)
    yield small_scene
    for p, m in sorted(modes.items(), key=lambda kv: -len(kv[0].parts)):
        os.chmod(p, m)


def test_the_scene_id_names_the_scene_and_tells_same_named_scenes_apart(tmp_path):
    from drivepose.testing import minimal_scene

    a = minimal_scene(tmp_path / "a" / "drive")
    b = minimal_scene(tmp_path / "b" / "drive", seed=1)
    id_a = store.scene_id(a)
    assert id_a.startswith("drive-") and store.scene_id(b).startswith("drive-") and id_a != store.scene_id(b)
    moved = tmp_path / "moved"
    shutil.move(a, moved)
    assert store.scene_id(moved) == id_a  # a moved scene keeps its folder in the cache
    os.utime(moved / "scene.json", ns=(1, 1))  # as a reconversion rewrites it
    assert store.scene_id(moved) != id_a
    with pytest.raises(store.DriveposeError, match="cannot read the scene description"):
        store.scene_id(tmp_path)


def test_scene_store_and_the_environment(tmp_path, monkeypatch, small_scene):
    monkeypatch.delenv(store.CACHE_DIR_ENV, raising=False)
    assert store.scene_store(small_scene) == small_scene
    assert store.scene_store(small_scene, tmp_path / "c") == (tmp_path / "c").resolve() / store.scene_id(small_scene)
    monkeypatch.setenv(store.CACHE_DIR_ENV, str(tmp_path / "env"))
    assert store.scene_store(small_scene).parent == (tmp_path / "env").resolve()
    assert store.scene_store(small_scene, store.IN_SCENE) == small_scene  # explicit: the scene, whatever the env
    # the built-in metrics' shared caches sit beside the runner's workdirs, in the cache folder too
    from drivepose_metrics._cache import cache_root

    workdir = metric_workdir(store.scene_store(small_scene), "p2m")
    assert cache_root(workdir) == store.scene_store(small_scene) / "cache" / "metrics" / "_geometry"


def test_evaluate_on_a_read_only_scene_with_cache_dir(bench_plugins, read_only, tmp_path):
    before = snapshot(read_only)
    cache = tmp_path / "A"
    first = evaluate_json(read_only, "--cache-dir", cache)
    assert all(not r["cached"] for r in first["results"]) and len(first["results"]) == 8
    folder = cache.resolve() / store.scene_id(read_only)
    assert first["store"] == str(folder)
    assert all(Path(r["path"]).is_relative_to(folder / "results") for r in first["results"])
    assert (folder / "cache" / "metrics" / "gt_distance").is_dir()
    assert snapshot(read_only) == before  # nothing written into the scene
    again = evaluate_json(read_only, "--cache-dir", cache)
    assert all(r["cached"] for r in again["results"])


def test_a_moved_cache_is_reused_whole(bench_plugins, small_scene, tmp_path):
    first = evaluate_json(small_scene, "--cache-dir", tmp_path / "A")
    shutil.move(tmp_path / "A", tmp_path / "B")
    moved = evaluate_json(small_scene, "--cache-dir", tmp_path / "B")
    assert all(r["cached"] for r in moved["results"])  # nothing recomputed
    assert [r["value"] for r in moved["results"]] == [r["value"] for r in first["results"]]
    calls = list((tmp_path / "B").rglob("calls-*"))
    assert calls and sum(len(p.read_text().splitlines()) for p in calls) == len(first["results"])  # one each
    assert not (small_scene / "results").exists() and not (small_scene / "cache").exists()


def test_the_environment_variable_is_the_default(bench_plugins, small_scene, tmp_path):
    env = {store.CACHE_DIR_ENV: str(tmp_path / "env")}
    doc = evaluate_json(small_scene, env=env)
    assert Path(doc["store"]).parent == (tmp_path / "env").resolve()
    assert not (small_scene / "results").exists()
    explicit = evaluate_json(small_scene, "--cache-dir", tmp_path / "flag", env=env)  # the option wins
    assert Path(explicit["store"]).parent == (tmp_path / "flag").resolve()


def test_without_cache_dir_results_stay_in_the_scene(bench_plugins, small_scene, monkeypatch):
    monkeypatch.delenv(store.CACHE_DIR_ENV, raising=False)
    doc = evaluate_json(small_scene)
    assert doc["store"] == str(small_scene)
    assert (small_scene / "results" / "gt_distance").is_dir()


def test_a_scene_that_cannot_be_written_asks_for_a_cache_dir(bench_plugins, small_scene, monkeypatch):
    monkeypatch.delenv(store.CACHE_DIR_ENV, raising=False)
    real_mkdir = Path.mkdir

    def refuse_in_scene(self, *args, **kwargs):
        if self.is_relative_to(small_scene):
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        return real_mkdir(self, *args, **kwargs)

    monkeypatch.setattr(Path, "mkdir", refuse_in_scene)
    result = run_cli("evaluate", small_scene, "--poses", "original", "--metrics", "gt_distance", code=1)
    error = result.exception  # the CLI's entry point prints it as one line
    assert isinstance(error, store.DriveposeError) and error.what.startswith("cannot write the evaluation cache")
    assert "--cache-dir" in error.fix and str(small_scene) in error.where


def test_bench_workers_store_in_the_cache_dir_and_leave_a_read_only_scene_untouched(bench_plugins, read_only, tmp_path):
    before = snapshot(read_only)
    cache = tmp_path / "cache"
    result = run_cli("bench", read_only, "--poses", "original,near,far", "--metrics", METRICS, "--cache-dir", cache,
                     "--executor", "process", "--workers", "2", "--no-plots", "--no-select", "--json")
    doc = json.loads(result.stdout)
    folder = cache.resolve() / store.scene_id(read_only)
    assert doc["out"] == str(folder / "bench") and (folder / "bench" / "leaderboard.json").is_file()
    assert (folder / "results" / "closeness").is_dir()
    assert doc["stats"]["computed"] == doc["stats"]["metric_jobs"] > 0
    assert snapshot(read_only) == before
    again = json.loads(run_cli("bench", read_only, "--poses", "original,near,far", "--metrics", METRICS,
                               "--cache-dir", cache, "--executor", "sequential", "--no-plots", "--no-select",
                               "--json").stdout)
    assert again["stats"]["computed"] == 0 and again["stats"]["cached"] == doc["stats"]["metric_jobs"]


def test_bench_does_not_write_selected_into_a_read_only_scene(bench_plugins, small_scene, tmp_path, monkeypatch):
    import drivepose.bench.runner as bench_runner

    monkeypatch.setattr(bench_runner, "_pose_sets_writable", lambda scene: False)
    result = run_cli("bench", small_scene, "--poses", "original,near,far", "--metrics", METRICS,
                     "--cache-dir", tmp_path / "cache", "--executor", "sequential", "--no-plots", "--json")
    selection = json.loads(result.stdout)["datasets"][0]["selection"]
    entry = next(iter(selection.values()))
    assert entry["path"] is None and "read-only" in entry["not_written"]
    assert "selected" not in os.listdir(small_scene / "pose_sets")


def test_the_commands_offer_the_option():
    from drivepose.cli.bench import bench
    from drivepose.cli.demo import demo
    from drivepose.cli.evaluate import evaluate

    for command in (evaluate, bench, demo):
        option = next(p for p in command.params if p.name == "cache_dir")
        assert option.envvar == store.CACHE_DIR_ENV


def test_demo_hands_the_cache_dir_to_the_bench(small_scene, tmp_path, monkeypatch):
    import drivepose.bench.runner as bench_runner
    import drivepose.cli.demo as demo_cli

    seen = {}

    def recording_bench(spec, progress, executor=None, cache_dir=None):
        seen["cache_dir"] = cache_dir
        return {"stats": {}}

    monkeypatch.setattr(demo_cli, "_demo_scene", lambda out, budget, progress, timings: small_scene)
    monkeypatch.setattr(demo_cli, "discover_optimizers", lambda budget: ([], []))
    monkeypatch.setattr(demo_cli, "metric_overrides", lambda budget: [])
    monkeypatch.setattr(bench_runner, "run_bench", recording_bench)
    run_cli("demo", "--quick", "--out", tmp_path / "demo", "--cache-dir", tmp_path / "cache", "--executor",
            "sequential", "--json")
    assert seen["cache_dir"] == tmp_path / "cache"
