"""Progress reporting that plugins receive: rich bars on stderr in a terminal, plain lines when stderr is a file or a
pipe, silent in library use and tests.

```python
with progress.task("rendering", total=len(frames)) as task:
    for ...:
        task.advance(1, loss=0.12)   # extra fields show after the bar
```
Plain lines (`PlainProgress`) name the task, its count, its fields, the elapsed time and the time left:
```
moisst calibration: started (0/400)
moisst calibration: 120/400 (30%) loss=0.0123 psnr=21.3 elapsed 0:03:05 eta 0:07:12
moisst calibration: done 400/400 in 0:10:05 loss=0.0101 psnr=24.1
```
one when a task starts, at most one every `PLAIN_INTERVAL_S` seconds while it runs and one when it ends.
`set_verbosity` (the CLI's `-q` / `-v`) silences them, or prints every update.
"""
from __future__ import annotations

import contextlib
import sys
import time
from typing import IO, Any, Callable, Iterator, Protocol

PLAIN_INTERVAL_S = 5.0  # seconds between two plain lines of one task (environment: DRIVEPOSE_PROGRESS_INTERVAL_S)
INTERVAL_ENV_VAR = "DRIVEPOSE_PROGRESS_INTERVAL_S"
QUIET, NORMAL, VERBOSE = "quiet", "normal", "verbose"
_verbosity = [NORMAL]


def set_verbosity(level: str) -> None:
    """QUIET: no progress and no messages but warnings; NORMAL; VERBOSE: a plain line for every update."""
    if level not in (QUIET, NORMAL, VERBOSE):
        raise ValueError(f"unknown verbosity {level!r}")
    _verbosity[0] = level


def verbosity() -> str:
    return _verbosity[0]


def plain_interval_s() -> float:
    """Seconds between two plain lines of a task: `DRIVEPOSE_PROGRESS_INTERVAL_S`, else `PLAIN_INTERVAL_S`."""
    import os

    text = os.environ.get(INTERVAL_ENV_VAR, "").strip()
    try:
        return max(0.0, float(text)) if text else PLAIN_INTERVAL_S
    except ValueError:
        return PLAIN_INTERVAL_S


class Task(Protocol):
    def advance(self, n: float = 1, **fields: Any) -> None: ...
    def update(self, **fields: Any) -> None: ...


class Progress(Protocol):
    def task(self, description: str, total: float | None = None) -> contextlib.AbstractContextManager[Task]: ...
    def log(self, message: str) -> None: ...


class _NullTask:
    def advance(self, n: float = 1, **fields: Any) -> None:
        pass

    def update(self, **fields: Any) -> None:
        pass


class NullProgress:
    """Reports nothing (library use, tests)."""

    @contextlib.contextmanager
    def task(self, description: str, total: float | None = None) -> Iterator[Task]:
        yield _NullTask()

    def log(self, message: str) -> None:
        pass


def _plain_fields(fields: dict[str, Any]) -> str:
    """`k=v ...` with floats to 4 significant digits."""
    return " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in fields.items())


def _format_fields(fields: dict[str, Any]) -> str:
    """`k=v ...` as rich text (escaped: a value is never read as markup)."""
    from rich.markup import escape

    return escape(_plain_fields(fields))


def _clock_text(seconds: float) -> str:
    seconds = int(round(max(0.0, seconds)))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


class _PlainTask:
    """One task of a `PlainProgress`: counts, fields and when it last printed."""

    def __init__(self, owner: PlainProgress, description: str, total: float | None):
        self._owner = owner
        self.description = description
        self.total = total
        self.completed = 0.0
        self.fields: dict[str, Any] = {}
        self.started = owner.clock()
        self._printed = self.started
        self._rate_base: tuple[float, float] | None = None  # (time, count) of the first advance
        owner.emit(f"{description}: started" + (f" (0/{_count(total)})" if total is not None else ""))

    def advance(self, n: float = 1, **fields: Any) -> None:
        self.completed += n
        self.fields.update(fields)
        if self._rate_base is None:  # a resumed run's first advance jumps: the rate starts after it
            self._rate_base = (self._owner.clock(), self.completed)
        self._maybe_print()

    def update(self, **fields: Any) -> None:
        self.fields.update(fields)
        self._maybe_print()

    def _maybe_print(self) -> None:
        now = self._owner.clock()
        if now - self._printed >= self._owner.interval_s:
            self._printed = now
            self._owner.emit(self._line(now))

    def _line(self, now: float) -> str:
        parts = [f"{self.description}: {_count(self.completed)}"]
        if self.total:
            parts[0] += f"/{_count(self.total)} ({100 * self.completed / self.total:.0f}%)"
        if self.fields:
            parts.append(_plain_fields(self.fields))
        parts.append(f"elapsed {_clock_text(now - self.started)}")
        eta = self.eta(now)
        if eta is not None:
            parts.append(f"eta {_clock_text(eta)}")
        return " ".join(parts)

    def eta(self, now: float) -> float | None:
        """Seconds left at the rate since the first advance (the whole run's rate before a second one)."""
        if not self.total or self.completed <= 0:
            return None
        t0, c0 = self._rate_base if self._rate_base is not None else (self.started, 0.0)
        if self.completed <= c0 or now <= t0:
            t0, c0 = self.started, 0.0
        if now <= t0:
            return None
        rate = (self.completed - c0) / (now - t0)
        return max(0.0, self.total - self.completed) / rate if rate > 0 else None

    def finish(self, failed: bool) -> None:
        now = self._owner.clock()
        count = _count(self.completed) + (f"/{_count(self.total)}" if self.total is not None else "")
        state = "stopped at" if failed else "done"
        if self.total is None and not self.completed:
            state, count = ("stopped" if failed else "done"), ""
        line = f"{self.description}: {' '.join(filter(None, [state, count]))} in {_clock_text(now - self.started)}"
        self._owner.emit(line + (f" {_plain_fields(self.fields)}" if self.fields else ""))


def _count(x: float) -> str:
    return f"{x:g}" if x != int(x) else str(int(x))


class PlainProgress:
    """Progress as plain lines on stderr (a log file, a pipe): a line when a task starts, at most one every
    `interval_s` seconds per task while it runs (0: every update), and one when it ends. `clock` and `stream`
    (default: `time.monotonic`, the current `sys.stderr`) can be replaced, e.g. by a fake clock in a test."""

    def __init__(self, interval_s: float = PLAIN_INTERVAL_S, clock: Callable[[], float] = time.monotonic,
                 stream: IO[str] | None = None):
        self.interval_s = interval_s
        self.clock = clock
        self._stream = stream

    def emit(self, line: str) -> None:
        stream = self._stream if self._stream is not None else sys.stderr
        print(line, file=stream, flush=True)

    @contextlib.contextmanager
    def task(self, description: str, total: float | None = None) -> Iterator[Task]:
        task = _PlainTask(self, str(description), total)
        try:
            yield task
        except BaseException:
            task.finish(failed=True)
            raise
        task.finish(failed=False)

    def log(self, message: str) -> None:
        self.emit(str(message))


class _RichTask:
    def __init__(self, bar, task_id):
        self._bar = bar
        self._id = task_id

    def advance(self, n: float = 1, **fields: Any) -> None:
        self._bar.update(self._id, advance=n, **({"info": _format_fields(fields)} if fields else {}))

    def update(self, **fields: Any) -> None:
        self._bar.update(self._id, info=_format_fields(fields))


class RichProgress:
    """rich progress bars on stderr with elapsed time and ETA, all in one live display; plain lines
    (`PlainProgress`) instead when `enabled` is False (stderr is not a terminal) or under `-v`; nothing but
    warnings under `-q` (the verbosity when it is created).

    rich allows one live display at a time, so a task opened inside another (a metric's bar inside a bench stage)
    becomes an extra, indented row of the same display and disappears when it ends; top-level rows stay.
    Messages (`log`) print above the bars.
    """

    def __init__(self, enabled: bool = True):
        from rich.console import Console

        self.console = Console(stderr=True)
        level = verbosity()
        self.quiet = level == QUIET
        self.enabled = enabled and level == NORMAL
        self._plain = None if self.enabled or self.quiet else \
            PlainProgress(interval_s=0.0 if level == VERBOSE else plain_interval_s())
        self._bar = None
        self._depth = 0

    @contextlib.contextmanager
    def task(self, description: str, total: float | None = None) -> Iterator[Task]:
        if self._plain is not None:
            with self._plain.task(description, total) as task:
                yield task
            return
        if not self.enabled:
            yield _NullTask()
            return
        from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn
        from rich.progress import Progress as RichBar

        if self._bar is None:
            self._bar = RichBar(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                TimeElapsedColumn(), TimeRemainingColumn(), TextColumn("{task.fields[info]}"),
                                console=self.console, transient=False)
            self._bar.start()
        bar = self._bar
        nested = self._depth > 0
        self._depth += 1
        from rich.markup import escape

        # descriptions are plain text: "[w1] moisst ..." (relayed worker rows) must not be read as rich markup
        task_id = bar.add_task(("  " if nested else "") + escape(description), total=total, info="")
        try:
            yield _RichTask(bar, task_id)
        finally:
            self._depth -= 1
            if nested:
                bar.remove_task(task_id)
            if self._depth == 0:
                bar.stop()
                self._bar = None

    def log(self, message: str) -> None:
        """Messages print with bars or plain lines; under `-q` only warnings do. `--json` runs get a NullProgress."""
        if self.quiet and not str(message).startswith("warning"):
            return
        if self._plain is not None:
            self._plain.log(message)
            return
        console = self._bar.console if self._bar is not None else self.console
        console.print(message, highlight=False, markup=False)
