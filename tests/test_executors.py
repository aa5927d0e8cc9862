"""Parallel executors: the process pool and Ray give the leaderboard of the sequential path, share its cache, ship
worker errors back, and `make_executor` checks its options."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from drivepose.bench.runner import run_bench
from drivepose.bench.spec import OptimizerEntry, from_cli
from drivepose.errors import ConfigError
from drivepose.parallel.executors import (
    EXECUTORS,
    Executor,
    ProcessExecutor,
    RayExecutor,
    SequentialExecutor,
    available_cores,
    make_executor,
)

METRICS = "gt_distance,closeness,picky"


def spec_for(scene: Path, out: Path, **options):
    return from_cli([scene], "original,near,far", METRICS, "all", out, plots=False, **options)


def board(doc):
    """What must not depend on the executor: rows (values, ranks, reasons), means, counts, votes, selection."""
    d = doc["datasets"][0]
    return {k: d[k] for k in ("rows", "mean", "improved", "vote", "selection", "ground_truth")}


def count_calls(path: Path) -> int:
    """How many times a test plugin ran (one line per call in its counter file, see conftest.py)."""
    return len(path.read_text().split()) if path.exists() else 0


def calls(scene: Path, metric: str) -> int:
    return count_calls(scene / "cache" / "metrics" / metric / f"calls-{metric}")


def test_process_pool_matches_sequential_and_shares_the_cache(bench_plugins, small_scene, tmp_path):
    twin = tmp_path / "twin"
    shutil.copytree(small_scene, twin)
    entries = [OptimizerEntry("shift", "shift"), OptimizerEntry("shift-big", "shift", overrides=["dx_m=0.2"])]
    seq = run_bench(spec_for(small_scene, tmp_path / "seq", optimizers=entries), executor=SequentialExecutor())
    par = run_bench(spec_for(twin, tmp_path / "par", optimizers=entries), executor=ProcessExecutor(workers=2))
    assert par["stats"]["executor"]["executor"] == "process"
    assert par["stats"]["optimizers_run"] == 2 and par["stats"]["computed"] == seq["stats"]["computed"] == 36
    for key in ("rows", "mean", "improved", "vote", "ground_truth"):
        assert board(par)[key] == board(seq)[key], key
    # every job ran exactly once, in the workers: 2 subsequences x 6 pose sets (with the reference) per metric
    assert calls(twin, "gt_distance") == calls(twin, "picky") == 12
    assert count_calls(twin / "runs" / "shift-runs") == 2
    # the cache is the same whichever executor ran a job: a sequential rerun computes nothing ...
    again = run_bench(spec_for(twin, tmp_path / "par", optimizers=entries), executor=SequentialExecutor())
    assert again["stats"]["computed"] == 0 and again["stats"]["optimizers_run"] == 0
    # ... and a pool rerun on the sequential scene neither computes nor starts a worker (jobs probed here)
    before = calls(small_scene, "gt_distance")
    rerun = run_bench(spec_for(small_scene, tmp_path / "seq", optimizers=entries), executor=ProcessExecutor(2))
    assert rerun["stats"]["computed"] == 0 and rerun["stats"]["cached"] == 36
    assert calls(small_scene, "gt_distance") == before
    assert board(rerun) == board(seq) | {"selection": board(rerun)["selection"]}


def test_worker_errors_come_back_with_the_job(bench_plugins, small_scene, tmp_path, monkeypatch):
    # `picky` raises a plain error for this pose set (the environment reaches the spawned workers)
    monkeypatch.setenv("DP_BENCH_BOOM", "far")
    with pytest.raises(RuntimeError, match="boom on far") as info:  # the worker's own exception, not run again
        run_bench(spec_for(small_scene, tmp_path / "o"), executor=ProcessExecutor(workers=2))
    assert any("raised by job" in n and "far" in n for n in info.value.__notes__)
    assert "Traceback" in str(info.value.__cause__)
    monkeypatch.delenv("DP_BENCH_BOOM")
    doc = run_bench(spec_for(small_scene, tmp_path / "o"), executor=ProcessExecutor(workers=2))
    assert doc["stats"]["cached"] > 0  # what finished before the error was stored


def test_make_executor_options():
    assert isinstance(make_executor("sequential"), SequentialExecutor)
    pool = make_executor("process", workers=3)
    assert isinstance(pool, ProcessExecutor) and pool.parallelism == 3 and pool.pool_size(2) == 2
    assert make_executor("process").parallelism == available_cores()
    with pytest.raises(ConfigError, match="unknown executor"):
        make_executor("threads")
    with pytest.raises(ConfigError, match="--address"):
        make_executor("process", address="auto")
    with pytest.raises(ConfigError, match="--workers"):
        make_executor("process", workers=0)


def test_every_executor_implements_the_protocol():
    """RayExecutor is built without starting Ray: the protocol's members need no running instance."""
    for executor, in_process in ((SequentialExecutor(), True), (ProcessExecutor(workers=2), False),
                                 (RayExecutor(workers=2), False)):
        with executor:
            assert isinstance(executor, Executor)
            assert executor.in_process is in_process and executor.name in EXECUTORS
            assert executor.parallelism >= 1
            assert executor.describe()["executor"] == executor.name
            assert executor.describe()["parallelism"] == executor.parallelism


def test_ray_executor_on_a_local_instance(bench_plugins, small_scene, tmp_path, monkeypatch):
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'drivepose[ray]')")
    # Ray workers are separate interpreters started by the raylet: they see the environment, not sys.path edits
    mod_dir = str(tmp_path / "benchmods")
    monkeypatch.setenv("PYTHONPATH", mod_dir + (":" + __import__("os").environ["PYTHONPATH"]
                                                 if __import__("os").environ.get("PYTHONPATH") else ""))
    seq = run_bench(spec_for(small_scene, tmp_path / "seq"), executor=SequentialExecutor())
    twin = tmp_path / "twin"
    shutil.copytree(small_scene, twin)
    shutil.rmtree(twin / "results")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        from progress_recorder import Recorder

        shown = Recorder()
        executor = RayExecutor(progress=shown)
        doc = run_bench(spec_for(twin, tmp_path / "ray"), executor=executor)
        assert doc["stats"]["executor"]["executor"] == "ray" and doc["stats"]["computed"] == 24
        # the running batches showed as rows of this process's display (relayed through a Ray queue actor)
        rows = shown.described(" on twin/")
        assert len(rows) == 8 and all(not r["open"] for r in rows)
        for key in ("rows", "mean", "improved", "vote", "ground_truth"):
            assert board(doc)[key] == board(seq)[key], key
        executor.close()  # an instance it did not start is left running
        assert ray.is_initialized()
        again = run_bench(spec_for(twin, tmp_path / "ray"), executor=executor)
        assert again["stats"]["computed"] == 0
    finally:
        ray.shutdown()


def _double_or_refuse(job):
    if job == "bad":
        raise ConfigError("bad option", f"job {job}", "fix it")
    return job * 2


def test_errors_name_the_job_and_results_stream():
    pool = ProcessExecutor(workers=2)
    assert sorted(r for _, r in pool.map(_double_or_refuse, [1, 2, 3])) == [2, 4, 6]
    with pytest.raises(ConfigError, match="bad option") as info:
        list(pool.map(_double_or_refuse, [1, "bad", 3]))
    assert any("raised by job bad" in n for n in info.value.__notes__)
    assert list(ProcessExecutor().map(_double_or_refuse, [5])) == [(5, 10)]  # auto + one job: in this process


def _threads(job):
    import os

    return os.environ["OMP_NUM_THREADS"], os.environ["MKL_NUM_THREADS"]


def test_workers_share_the_cores_without_oversubscribing(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)  # a lower value set here would stand
    expected = str(max(1, available_cores() // 2))
    got = [r for _, r in ProcessExecutor(workers=2).map(_threads, [0, 1])]
    assert got == [(expected, expected)] * 2  # set before the worker imports torch / numpy
    torch = pytest.importorskip("torch")
    from drivepose.parallel.executors import limit_threads

    before = torch.get_num_threads()
    for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
        monkeypatch.setenv(name, "x")  # restored after the test
    try:
        limit_threads(1)  # torch already imported (a Ray worker reused across jobs): its pool is resized
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
