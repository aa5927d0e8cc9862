"""Progress of jobs in worker processes reaches the parent's display (drivepose.parallel.relay)."""
from __future__ import annotations

import queue

from progress_recorder import Recorder

from drivepose.bench.runner import run_bench
from drivepose.bench.spec import OptimizerEntry, from_cli
from drivepose.parallel.executors import ProcessExecutor
from drivepose.parallel.relay import ProgressRelay, QueueProgress, current_progress, job_scope


def test_relay_replays_tasks_counts_fields_and_logs():
    q = queue.Queue()
    parent = Recorder()
    relay = ProgressRelay(parent)
    with job_scope(q, 7, "moisst on scene"):
        progress = current_progress()
        assert isinstance(progress, QueueProgress)
        with progress.task("calibration", total=10) as task:
            for _ in range(10):  # throttled: most updates are coalesced, the closing count is exact
                task.advance(1, loss=0.5)
            relay.drain(q.get_nowait)
            (row,) = parent.described("calibration")
            assert row["open"] and row["total"] == 10 and row["completed"] >= 1
        progress.log("halfway")
    relay.drain(q.get_nowait)
    (job_row,) = parent.described("moisst on scene")
    (row,) = parent.described("calibration")
    assert row["completed"] == 10 and row["fields"] == {"loss": 0.5} and not row["open"]
    assert not job_row["open"] and job_row["description"].startswith("[w1] ")
    assert parent.logs == ["[w1] halfway"]
    # after a job ended, late events of it are ignored; without a queue nothing is sent
    relay.handle(("log", 7, "late"))
    assert parent.logs == ["[w1] halfway"]
    with job_scope(None, 8, "x"):
        assert type(current_progress()).__name__ == "NullProgress"


def _report(n):
    from drivepose.parallel.relay import current_progress

    progress = current_progress()
    with progress.task(f"job {n}", total=3) as task:
        for _ in range(3):
            task.advance(1, job=n)
    progress.log(f"done {n}")
    return n


def test_process_pool_relays_worker_progress():
    parent = Recorder()
    with ProcessExecutor(workers=2, progress=parent) as pool:
        assert sorted(r for _, r in pool.map(_report, [1, 2, 3])) == [1, 2, 3]
    for n in (1, 2, 3):
        (row,) = parent.described(f"job {n}")
        assert row["completed"] == 3 and row["total"] == 3 and not row["open"]
        assert row["description"].split()[0] in ("[w1]", "[w2]")
        assert any(m.endswith(f"done {n}") for m in parent.logs)
    job_rows = [r for r in parent.rows.values() if r["total"] is None]  # one per job, named by its label
    assert sorted(r["description"].split()[1] for r in job_rows) == ["1", "2", "3"]
    assert all(not r["open"] for r in parent.rows.values())


def test_bench_shows_running_optimizers_and_metric_batches(bench_plugins, small_scene, tmp_path):
    parent = Recorder()
    spec = from_cli([small_scene], "original,near", "gt_distance", "all", tmp_path / "out", plots=False,
                    optimizers=[OptimizerEntry("shift", "shift"), OptimizerEntry("shift-big", "shift",
                                                                                  overrides=["dx_m=0.2"])])
    with ProcessExecutor(workers=2, progress=parent) as pool:
        doc = run_bench(spec, parent, executor=pool)
    assert doc["stats"]["optimizers_run"] == 2
    # a row per optimizer job while it ran, with the optimizer's own bar inside it
    assert len(parent.described("(shift) on small")) == 2
    shifted = parent.described("shifting")
    assert len(shifted) == 2 and all(r["completed"] == 2 and r["total"] == 2 for r in shifted)
    # metric batches ran in the workers and showed as rows too
    assert parent.described("gt_distance on small/")
    assert all(not r["open"] for r in parent.rows.values())
