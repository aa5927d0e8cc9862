"""Progress of jobs running in other processes, shown in this process's display.

A parallel executor gives each worker a queue (`multiprocessing` queue for the process pool, a
`ray.util.queue.Queue` actor for Ray). While a job runs there, the `Progress` its code receives
(`current_progress()`, what `JobContext.progress` is in a worker) turns every `task(...)`, `advance(...)`,
`update(...)` and `log(...)` into a small picklable event on that queue; the parent's executor polls the queue while
it waits for results and `ProgressRelay` replays the events on the parent's `Progress`:

```
optimize                         ━━━━━━━━━━━━━━━         0/4 0:03:10 -:--:--
  [w1] moisst (moisst) on scene   ...                        0:03:10
  [w1] calibration (2 subsequences) ━━━━━━━━━━━━    120/400 0:03:05 0:06:40 loss=0.0123 rot=1.2
  [w2] nerfacto (nerfacto) on scene                          0:03:10
  [w2] nerfacto 000               ━━━━━━━━━━━━━━━━   900/1500 0:02:30 0:01:40 loss=0.0101
```
one row per running job (elapsed time) and one per task inside it (its own bar, fields and ETA), prefixed with the
worker (`w1`, `w2`, ... in the order workers first report); the rows of a job go away when it finishes, worker
messages print above the bars with the same prefix. Updates are throttled in the worker (`min_interval_s`) and
carry the absolute count, so nothing is lost when they are coalesced.
"""
from __future__ import annotations

import contextlib
import os
import queue as queue_module
import time
from typing import Any, Callable, Iterator

from ..progress import NullProgress, Progress

# Event tuples: (kind, job key, ...). Kinds: start (label, pid), open (task id, description, total),
# update (task id, completed, fields), close (task id, completed, fields), log (message), end ().
_CURRENT: list[Progress] = []  # the running job's progress in this (worker) process


def current_progress() -> Progress:
    """The progress of the job running in this process (a `QueueProgress` in a relaying worker), else a
    `NullProgress`."""
    return _CURRENT[-1] if _CURRENT else NullProgress()


class WorkerProgress:
    """A `Progress` that forwards to whichever job is running in this process when it is called (what an
    unpickled `JobContext` holds: the context outlives its jobs in a worker)."""

    @contextlib.contextmanager
    def task(self, description: str, total: float | None = None) -> Iterator[Any]:
        with current_progress().task(description, total) as task:
            yield task

    def log(self, message: str) -> None:
        current_progress().log(message)


class _QueueTask:
    def __init__(self, owner: QueueProgress, task_id: int):
        self._owner = owner
        self._id = task_id
        self.completed = 0.0
        self.fields: dict[str, Any] = {}
        self._sent = 0.0

    def advance(self, n: float = 1, /, **fields: Any) -> None:
        self.completed += n
        self.fields.update(fields)
        self._maybe_send()

    def update(self, **fields: Any) -> None:
        self.fields.update(fields)
        self._maybe_send()

    def _maybe_send(self) -> None:
        now = time.monotonic()
        if now - self._sent >= self._owner.min_interval_s:
            self._sent = now
            self._owner.send("update", self._id, self.completed, _plain(self.fields))


def _plain(fields: dict[str, Any]) -> dict[str, Any]:
    """Fields as plain Python numbers / text (a torch or numpy scalar must not travel, nor fail to)."""
    out = {}
    for k, v in fields.items():
        if isinstance(v, (bool, int, float, str)) or v is None:
            out[k] = v
        elif hasattr(v, "item"):
            try:
                out[k] = v.item()
            except (TypeError, ValueError):
                out[k] = str(v)
        else:
            out[k] = str(v)
    return out


class QueueProgress:
    """The `Progress` of one job in a worker: events on `queue` (anything with `put`), keyed by `job_key`."""

    def __init__(self, queue: Any, job_key: Any, min_interval_s: float = 0.5):
        self.queue = queue
        self.job_key = job_key
        self.min_interval_s = min_interval_s
        self._next = 0

    def send(self, kind: str, *payload: Any) -> None:
        try:
            self.queue.put((kind, self.job_key, *payload))
        except Exception:  # noqa: BLE001 - progress is best effort: the job itself must never fail for it
            pass

    @contextlib.contextmanager
    def task(self, description: str, total: float | None = None) -> Iterator[_QueueTask]:
        self._next += 1
        task = _QueueTask(self, self._next)
        self.send("open", task._id, str(description), total)
        try:
            yield task
        finally:
            self.send("close", task._id, task.completed, _plain(task.fields))

    def log(self, message: str) -> None:
        self.send("log", str(message))


@contextlib.contextmanager
def job_scope(queue: Any, job_key: Any, label: str) -> Iterator[None]:
    """Run a job in this worker with its progress going to `queue` (nothing happens when `queue` is None)."""
    if queue is None:
        yield
        return
    progress = QueueProgress(queue, job_key)
    progress.send("start", label, os.getpid())
    _CURRENT.append(progress)
    try:
        yield
    finally:
        _CURRENT.pop()
        progress.send("end")


class ProgressRelay:
    """Replays worker events on `progress` (the parent's). `drain(get)` handles every event `get()` returns until
    it raises `queue.Empty`; `finish(job_key, get)` waits briefly for a finished job's last events, `end(job_key)`
    closes its rows at once (a worker that died sends nothing more); `close()` closes every row left."""

    def __init__(self, progress: Progress):
        self.progress = progress
        self._workers: dict[Any, str] = {}  # pid -> "w1"
        self._jobs: dict[Any, dict[str, Any]] = {}  # job key -> {"tag", "row", "tasks": {task id: (cm, task, done)}}
        self._ended: set[Any] = set()

    def _open(self, description: str, total: float | None) -> tuple[Any, Any]:
        cm = self.progress.task(description, total)
        return cm, cm.__enter__()

    def handle(self, event: tuple) -> None:
        kind, key, *payload = event
        if key in self._ended:
            return
        if kind == "start":
            label, pid = payload
            tag = self._workers.setdefault(pid, f"w{len(self._workers) + 1}")
            self._jobs[key] = {"tag": tag, "row": self._open(f"[{tag}] {label}", None), "tasks": {}}
            return
        job = self._jobs.get(key)
        if job is None:  # events of a job whose start was lost: nothing to attach them to
            return
        if kind == "open":
            task_id, description, total = payload
            cm, task = self._open(f"[{job['tag']}] {description}", total)
            job["tasks"][task_id] = [cm, task, 0.0]
        elif kind in ("update", "close"):
            task_id, completed, fields = payload
            entry = job["tasks"].get(task_id)
            if entry is None:
                return
            cm, task, done = entry
            task.advance(max(0.0, completed - done), **fields)
            entry[2] = max(done, completed)
            if kind == "close":
                del job["tasks"][task_id]
                cm.__exit__(None, None, None)
        elif kind == "log":
            self.progress.log(f"[{job['tag']}] {payload[0]}")
        elif kind == "end":
            self.end(key)

    def drain(self, get: Callable[[], tuple]) -> int:
        n = 0
        while True:
            try:
                event = get()
            except queue_module.Empty:
                return n
            except (EOFError, OSError):  # the queue went away with a killed pool
                return n
            self.handle(event)
            n += 1

    def finish(self, key: Any, get: Callable[[float], tuple], timeout_s: float = 2.0) -> None:
        """A job's result came back: handle events until its own `end` (sent before the result, but on another
        channel, so it may still be on its way) or `timeout_s`, then close its rows. `get(timeout)` blocks at most
        `timeout` seconds and raises `queue.Empty`."""
        deadline = time.monotonic() + timeout_s
        while key not in self._ended:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            try:
                event = get(left)
            except queue_module.Empty:
                break
            except (EOFError, OSError):
                break
            self.handle(event)
        self.end(key)

    def end(self, key: Any) -> None:
        self._ended.add(key)
        job = self._jobs.pop(key, None)
        if job is None:
            return
        for cm, _, _ in reversed(list(job["tasks"].values())):
            cm.__exit__(None, None, None)
        job["row"][0].__exit__(None, None, None)

    def close(self) -> None:
        for key in list(self._jobs):
            self.end(key)


def relays(progress: Progress | None) -> bool:
    """Whether relaying to `progress` shows anything (not for no progress or a `NullProgress`)."""
    return progress is not None and not isinstance(progress, NullProgress)


__all__ = ["current_progress", "WorkerProgress", "QueueProgress", "job_scope", "ProgressRelay", "relays"]
