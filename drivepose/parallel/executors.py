"""Where independent jobs run: in this process, in a local process pool, or on a Ray cluster. The bench runs its
optimizer and metric jobs on one (`drivepose.bench.runner`), a two-stage neural-field optimizer its subsequences
(`drivepose.nerf.stages`).

```python
from drivepose.bench.runner import run_bench
from drivepose.parallel.executors import make_executor

with make_executor("process", workers=2) as executor:        # or "sequential", or "ray" (address=...)
    doc = run_bench(spec, progress, executor=executor)
```
Every executor implements the `Executor` protocol: `map(fn, jobs)` yields `(job, result)` as each job finishes, in
any order; `name`, `in_process`, `parallelism` and `describe()` tell the caller how the jobs run; `close()` (or the
`with` block) releases the workers. `fn` is a picklable callable (a module-level function bound to its context
with `functools.partial`); it is pickled once per `map` call and unpickled once per worker, so a worker keeps what
`fn` holds (opened scenes, prepared metrics) between jobs.

- `SequentialExecutor`: one job after the other in this process (`in_process = True`: the bench runner hands it
  single metric jobs, with no probe for stored results).
- `ProcessExecutor`: a `concurrent.futures` pool of spawned processes (spawn, not fork: the parent may hold torch /
  OpenMP / COLMAP threads, which do not survive a fork), at most `workers` (default: the cores), started on demand
  and kept between `map` calls until `close()` (a `with` block), so a bench's stages share the workers and their
  imports. Each limits torch / OpenMP / BLAS threads to `cores // workers` (or `OMP_NUM_THREADS` if lower) so
  the workers together do not oversubscribe the machine. With `workers=None` (auto), no worker started yet and a
  single job (or a single core), the job runs in this process instead (nothing to parallelise, and it keeps every
  core).
- `RayExecutor`: one Ray task per job on the instance at `address` (or the one this process already initialised,
  or a new local one), each task asking for `cpus_per_job` CPUs and using that many threads.

A job that raises in a worker stops the run like the sequential path does: the worker's exception is re-raised
here (its traceback as the cause, a note naming the job and the worker) and the other jobs are stopped. Finished
results are stored, so a rerun resumes. A worker that dies (killed, out of memory) is a `DriveposeError` naming the
job. (Jobs that share work on one scene are safe side by side by construction: the COLMAP feature database is
built once under a file lock and each triangulation reads its own copy, `drivepose_metrics.colmap`; nothing is
retried.)

Progress: given a `progress` (the CLI's display), both parallel executors relay what jobs report in their workers
(stage bars with iteration counts, loss and ETA; messages) to it, one row per running job
(`drivepose.parallel.relay`); the sequential executor runs jobs with the caller's progress anyway.
"""
from __future__ import annotations

import os
import pickle
import sys
import traceback
import uuid
from typing import Any, Callable, Iterator, Protocol, Sequence, TypeVar, runtime_checkable

from ..errors import ConfigError, DriveposeError, MissingDependencyError
from ..progress import Progress
from . import relay as _relay

J = TypeVar("J")
R = TypeVar("R")

EXECUTORS = ("process", "sequential", "ray")
# Environment variables the native thread pools read when they start (torch's OpenMP, MKL, OpenBLAS, numexpr).
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")


@runtime_checkable
class Executor(Protocol):
    """What the bench runner, the CLI and the neural-field optimizers use of an executor."""

    name: str
    """Short name, as `--executor` spells it (`sequential`, `process`, `ray`)."""
    in_process: bool
    """True when jobs run in this process with the caller's progress (nothing to relay, nothing to spread)."""

    @property
    def parallelism(self) -> int:
        """How many jobs run at once, at least 1 (the bench's ETA divides the remaining work by it)."""
        ...

    def map(self, fn: Callable[[J], R], jobs: Sequence[J]) -> Iterator[tuple[J, R]]:
        """Run `fn` on every job; yield (job, result) as each finishes, in any order; an exception stops the run."""
        ...

    def describe(self) -> dict[str, Any]:
        """A JSON-able description for result files: `executor` (the name), `parallelism` and its own options."""
        ...

    def close(self) -> None:
        """Release the workers (a process pool, a Ray instance this executor started); `map` may start new ones."""
        ...

    def __enter__(self) -> Executor:
        """The executor itself; leaving the `with` block closes it."""
        ...

    def __exit__(self, *exc: Any) -> None:
        """`close()`."""
        ...


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask, which containers and `taskset` narrow)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def limit_threads(threads: int) -> None:
    """Cap the native thread pools of this (worker) process at `threads`: the environment for libraries not
    imported yet, torch's intra-op pool if it is."""
    threads = max(1, int(threads))
    for name in THREAD_VARIABLES:
        os.environ[name] = str(threads)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(threads)


def _thread_limit_of_environment() -> int | None:
    try:
        return max(1, int(os.environ["OMP_NUM_THREADS"]))
    except (KeyError, ValueError):
        return None


class _ClosedOnExit:
    """`with executor:` closes it on the way out."""

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class SequentialExecutor(_ClosedOnExit):
    """Runs jobs one after the other in this process (the library default)."""

    name = "sequential"
    in_process = True

    @property
    def parallelism(self) -> int:
        return 1

    def map(self, fn: Callable[[J], R], jobs: Sequence[J]) -> Iterator[tuple[J, R]]:
        for job in jobs:
            yield job, fn(job)

    def describe(self) -> dict[str, Any]:
        return {"executor": self.name, "parallelism": self.parallelism}

    def close(self) -> None:
        pass  # no workers


# --- what a worker sends back --------------------------------------------------------------------------------
def _label(job: Any) -> str:
    return str(getattr(job, "label", job))


def _outcome(fn: Callable[[Any], Any], job: Any) -> tuple:
    """("ok", result) or ("error", exception that survives pickling, traceback text, pid)."""
    try:
        return ("ok", fn(job))
    except Exception as e:  # noqa: BLE001 - shipped back and re-raised in the parent
        text = traceback.format_exc()
        try:
            pickle.loads(pickle.dumps(e))
            error: BaseException = e
        except Exception:  # noqa: BLE001 - an exception class whose constructor pickling cannot replay
            error = DriveposeError(f"{type(e).__name__}: {e}", f"job {_label(job)}",
                                   "see the worker traceback above; rerun to resume")
        return ("error", error, text, os.getpid())


class RemoteTraceback(Exception):
    """The traceback of an exception raised in a worker (the `__cause__` of the re-raised exception)."""

    def __init__(self, text: str):
        super().__init__(text)
        self.text = text

    def __str__(self) -> str:
        return f"\n\"\"\"\n{self.text}\"\"\""


def _unwrap(outcome: tuple, job: Any, where: str) -> Any:
    if outcome[0] == "ok":
        return outcome[1]
    _, error, text, pid = outcome
    error.add_note(f"raised by job {_label(job)} in {where} (pid {pid})")
    raise error from RemoteTraceback(text)


# --- local process pool --------------------------------------------------------------------------------------
_WORKER_FN: dict[str, Callable[[Any], Any]] = {}  # the one `fn` of this worker process (token -> fn)
_PROGRESS_QUEUE: list[Any] = []  # the process pool's progress queue, in its workers (set by the initializer)


def _die_with_parent(parent_pid: int) -> None:
    """Linux: end this worker when the bench process ends (killed, crashed), instead of finishing a long job
    (an optimizer) as an orphan. Elsewhere the pool's own shutdown is all there is."""
    try:
        import ctypes
        import signal

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent_pid:  # the parent ended before the signal was armed
        os._exit(1)


def _init_process_worker(threads: int, parent_pid: int, progress_queue: Any = None) -> None:
    _die_with_parent(parent_pid)
    limit_threads(threads)
    _PROGRESS_QUEUE[:] = [progress_queue]


def _worker_fn(token: str, fn_bytes: bytes) -> Callable[[Any], Any]:
    """The `fn` of a `map` call, unpickled once per worker (it keeps its opened scenes and metrics between jobs)."""
    if token not in _WORKER_FN:
        _WORKER_FN.clear()
        _WORKER_FN[token] = pickle.loads(fn_bytes)
    return _WORKER_FN[token]


def _run_in_process_worker(token: str, fn_bytes: bytes, job: Any, key: int = 0) -> tuple:
    fn = _worker_fn(token, fn_bytes)
    with _relay.job_scope(_PROGRESS_QUEUE[0] if _PROGRESS_QUEUE else None, key, _label(job)):
        return _outcome(fn, job)


class ProcessExecutor(_ClosedOnExit):
    """A local pool of `workers` spawned processes (default: one per core), kept from one `map` call to the next
    (the workers import torch / COLMAP / open3d once per bench, not once per stage) until `close()`."""

    name = "process"
    in_process = False  # jobs run in the workers (a lone job with `workers=None` runs here, see `map`)

    def __init__(self, workers: int | None = None, threads_per_worker: int | None = None,
                 start_method: str = "spawn", progress: Progress | None = None, poll_s: float = 0.25):
        if workers is not None and workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {workers}", "--workers", "pass 1 or more")
        self.workers = workers
        self.threads_per_worker = threads_per_worker
        self.start_method = start_method
        self.progress = progress  # where the workers' progress is relayed (None: not relayed)
        self.poll_s = poll_s  # how often the relayed progress is polled while jobs run
        self._pool: Any = None
        self._queue: Any = None
        self._keys = 0

    @property
    def parallelism(self) -> int:
        return self.workers or available_cores()

    def pool_size(self, jobs: int) -> int:
        return max(1, min(self.parallelism, jobs))

    def _get_pool(self) -> Any:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        if self._pool is None:
            # processes start on demand (a 1-job stage starts one); threads split the cores between all of them
            threads = self.threads_per_worker or max(1, available_cores() // self.parallelism)
            threads = min(threads, _thread_limit_of_environment() or threads)  # a lower OMP_NUM_THREADS stands
            context = multiprocessing.get_context(self.start_method)
            self._queue = context.Queue() if _relay.relays(self.progress) else None
            self._pool = ProcessPoolExecutor(self.parallelism, mp_context=context, initializer=_init_process_worker,
                                             initargs=(threads, os.getpid(), self._queue))
        return self._pool

    def _kill_pool(self) -> None:
        """Stop every worker now (an error or an interrupt; finished results are stored)."""
        pool, self._pool = self._pool, None
        self._drop_queue()  # a queue whose writers were terminated may be corrupt: the next pool gets a new one
        if pool is None:
            return
        pool.shutdown(wait=False, cancel_futures=True)
        for process in list((getattr(pool, "_processes", None) or {}).values()):
            process.terminate()

    def _drop_queue(self) -> None:
        q, self._queue = self._queue, None
        if q is not None:
            q.close()
            q.cancel_join_thread()

    def close(self) -> None:
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True)
        self._drop_queue()

    def __del__(self) -> None:
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.shutdown(wait=False)

    def map(self, fn: Callable[[J], R], jobs: Sequence[J]) -> Iterator[tuple[J, R]]:
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        jobs = list(jobs)
        if not jobs:
            return
        size = self.pool_size(len(jobs))
        if size == 1 and self.workers is None and self._pool is None:
            # auto and nothing to spread (and no workers yet): keep every core in this process
            yield from SequentialExecutor().map(fn, jobs)
            return
        pool = self._get_pool()
        token, fn_bytes = uuid.uuid4().hex, pickle.dumps(fn)
        where = f"a worker process of {self.parallelism}"
        relay = _relay.ProgressRelay(self.progress) if self._queue is not None else None
        finished = False
        try:
            pending = {}
            for job in jobs:
                self._keys += 1
                pending[pool.submit(_run_in_process_worker, token, fn_bytes, job, self._keys)] = (job, self._keys)
            while pending:
                done, _ = wait(pending, timeout=self.poll_s if relay else None, return_when=FIRST_COMPLETED)
                if relay is not None:
                    relay.drain(self._queue.get_nowait)
                for future in done:
                    job, key = pending.pop(future)
                    try:
                        outcome = future.result()
                    except BrokenProcessPool:
                        running = ", ".join(_label(j) for j in [job, *(j for j, _ in pending.values())][:3])
                        raise DriveposeError(f"a worker process died while running {running}",
                                             f"process pool of {self.parallelism}",
                                             "rerun to resume (finished results are stored); if it ran out of "
                                             "memory, pass fewer --workers") from None
                    if relay is not None:
                        relay.finish(key, lambda t: self._queue.get(timeout=t))
                    yield job, _unwrap(outcome, job, where)
            finished = True
        finally:
            if relay is not None:
                relay.close()
            if not finished:
                self._kill_pool()

    def describe(self) -> dict[str, Any]:
        return {"executor": self.name, "parallelism": self.parallelism, "workers": self.workers or "auto"}


# --- Ray -----------------------------------------------------------------------------------------------------
def _run_in_ray_worker(token: str, fn_box: list, job: Any, threads: int, progress_queue: Any = None,
                       key: int = 0) -> tuple:
    """A Ray task: `fn_box` holds the ObjectRef of `fn` (in a list, so Ray does not fetch it for every task);
    the worker fetches it once per `map` call. `progress_queue`: a `ray.util.queue.Queue` (or None)."""
    if token not in _WORKER_FN:
        import ray

        _WORKER_FN.clear()
        _WORKER_FN[token] = ray.get(fn_box[0])
    limit_threads(threads)
    with _relay.job_scope(_RayPut(progress_queue) if progress_queue is not None else None, key, _label(job)):
        return _outcome(_WORKER_FN[token], job)


class _RayPut:
    """`put` of a `ray.util.queue.Queue` that never blocks the job (progress is best effort)."""

    def __init__(self, queue: Any):
        self._queue = queue

    def put(self, item: Any) -> None:
        self._queue.put_nowait(item)


def _ray_getter(queue: Any, block: bool = False) -> Callable[..., Any]:
    """`get()` (or `get(timeout)` with `block`) of a `ray.util.queue.Queue` raising `queue.Empty` when empty."""
    import queue as queue_module

    def get(timeout: float | None = None) -> Any:
        try:
            return queue.get(block=True, timeout=timeout) if block else queue.get_nowait()
        except Exception as e:  # ray.util.queue.Empty is its own class
            if type(e).__name__ == "Empty":
                raise queue_module.Empty from None
            raise
    return get


def _import_ray() -> Any:
    try:
        import ray
    except ModuleNotFoundError:
        raise MissingDependencyError("the ray executor needs the optional package 'ray', which is not installed",
                                     "--executor ray",
                                     "pip install 'drivepose[ray]' (or pip install ray), or use --executor process"
                                     ) from None
    return ray


class RayExecutor(_ClosedOnExit):
    """One Ray task per job. `address`: a running cluster (`ray start --head`, `auto`, `ray://host:10001`);
    without one, the Ray instance this process already initialised, else a new local instance with `workers`
    CPUs (default: the cores here). Scene folders must be on a file system every Ray node sees at the same path.
    """

    name = "ray"
    in_process = False

    def __init__(self, address: str | None = None, workers: int | None = None, cpus_per_job: int = 1,
                 init_options: dict[str, Any] | None = None, progress: Progress | None = None,
                 poll_s: float = 0.5):
        if workers is not None and workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {workers}", "--workers", "pass 1 or more")
        self.address = address
        self.workers = workers
        self.cpus_per_job = max(1, int(cpus_per_job))
        self.init_options = dict(init_options or {})
        self.progress = progress  # as ProcessExecutor.progress
        self.poll_s = poll_s
        self._started = False
        self._keys = 0

    @property
    def parallelism(self) -> int:
        if self.workers:
            return self.workers
        ray = sys.modules.get("ray")
        if ray is not None and ray.is_initialized():
            return max(1, int(ray.cluster_resources().get("CPU", 1)) // self.cpus_per_job)
        return available_cores()

    def _ensure_ray(self) -> Any:
        ray = _import_ray()
        if ray.is_initialized():
            return ray
        options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, **self.init_options}
        plugins = os.environ.get("DRIVEPOSE_PLUGINS")
        if plugins and self.address:  # a cluster's workers do not inherit this process's environment
            options.setdefault("runtime_env", {"env_vars": {"DRIVEPOSE_PLUGINS": plugins}})
        if self.address:
            options["address"] = self.address
        else:
            options.setdefault("num_cpus", self.workers or available_cores())
        try:
            ray.init(**options)
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise DriveposeError(f"cannot start or reach Ray: {str(e).strip().splitlines()[0] if str(e) else e!r}",
                                 f"--address {self.address}" if self.address else "local Ray instance",
                                 "check the address (`ray status` on the head node) or use --executor process"
                                 ) from None
        self._started = True
        return ray

    def map(self, fn: Callable[[J], R], jobs: Sequence[J]) -> Iterator[tuple[J, R]]:
        jobs = list(jobs)
        if not jobs:
            return
        ray = self._ensure_ray()
        task = ray.remote(num_cpus=self.cpus_per_job, max_retries=0)(_run_in_ray_worker)
        token = uuid.uuid4().hex
        fn_box = [ray.put(fn)]
        limit = self.workers or len(jobs)  # tasks in flight; Ray queues the rest on its own anyway
        queue = list(jobs)
        pending: dict[Any, Any] = {}
        progress_queue = relay = None
        if _relay.relays(self.progress):
            from ray.util.queue import Queue

            progress_queue = Queue(actor_options={"num_cpus": 0})
            relay = _relay.ProgressRelay(self.progress)
        finished = False
        try:
            while queue or pending:
                while queue and len(pending) < limit:
                    job = queue.pop(0)
                    self._keys += 1
                    ref = task.remote(token, fn_box, job, self.cpus_per_job, progress_queue, self._keys)
                    pending[ref] = (job, self._keys)
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=self.poll_s if relay else None)
                if relay is not None:
                    relay.drain(_ray_getter(progress_queue))
                if not ready:
                    continue
                job, key = pending.pop(ready[0])
                try:
                    outcome = ray.get(ready[0])
                except ray.exceptions.RayError as e:  # the worker died or the task could not run
                    raise DriveposeError(f"Ray could not run {_label(job)}: {type(e).__name__}: "
                                         f"{str(e).strip().splitlines()[0] if str(e) else ''}", "ray executor",
                                         "rerun to resume (finished results are stored)") from None
                if relay is not None:
                    relay.finish(key, _ray_getter(progress_queue, block=True))
                yield job, _unwrap(outcome, job, "a Ray worker")
            finished = True
        finally:
            if relay is not None:
                relay.close()
                try:
                    progress_queue.shutdown()
                except Exception:  # noqa: BLE001 - the queue actor ends with the Ray instance anyway
                    pass
            if not finished:
                for ref in pending:
                    try:
                        ray.cancel(ref, force=True)
                    except Exception:  # noqa: BLE001 - best effort; the run is stopping anyway
                        pass

    def close(self) -> None:
        """Shut down the Ray instance this executor started (one it found running is left alone)."""
        if self._started:
            import ray

            ray.shutdown()
            self._started = False

    def describe(self) -> dict[str, Any]:
        return {"executor": self.name, "parallelism": self.parallelism, "address": self.address,
                "cpus_per_job": self.cpus_per_job}


def make_executor(name: str = "process", workers: int | None = None, address: str | None = None,
                  progress: Progress | None = None) -> Executor:
    """The executor of `--executor NAME [--workers N] [--address ADDR]`; the workers' progress is relayed to
    `progress` (the CLI's display)."""
    if name == "sequential":
        if workers not in (None, 1):
            raise ConfigError(f"--workers {workers} needs a parallel executor", "--executor sequential",
                              "use --executor process")
        return SequentialExecutor()
    if address is not None and name != "ray":
        raise ConfigError("--address is an option of the Ray executor", f"--executor {name}",
                          "add --executor ray")
    if name == "process":
        return ProcessExecutor(workers, progress=progress)
    if name == "ray":
        _import_ray()  # fail before any work when ray is missing
        return RayExecutor(address, workers, progress=progress)
    raise ConfigError(f"unknown executor {name!r}", "--executor", f"use one of {', '.join(EXECUTORS)}")


__all__ = ["Executor", "SequentialExecutor", "ProcessExecutor", "RayExecutor", "make_executor", "EXECUTORS",
           "available_cores", "limit_threads", "RemoteTraceback"]
