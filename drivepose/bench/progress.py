"""One rich progress display for a whole bench: a bar per stage (with elapsed time and ETA), plugin bars nested in it.

`drivepose.progress.RichProgress` opens one live display per task, and rich allows one at a time, so a metric that
opens its own task inside the bench's stage bar needs this: nested tasks become extra rows of the same display and
disappear when they end; stage rows stay. Messages (`log`) print above the bars.
"""
from __future__ import annotations

import contextlib
from typing import Any, Iterator


def _fields(fields: dict[str, Any]) -> str:
    return " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in fields.items())


class _Null:
    def advance(self, n: float = 1, **fields: Any) -> None:
        pass

    def update(self, **fields: Any) -> None:
        pass


class _Row:
    def __init__(self, bar: Any, task_id: Any):
        self._bar = bar
        self._id = task_id

    def advance(self, n: float = 1, **fields: Any) -> None:
        self._bar.update(self._id, advance=n, **({"info": _fields(fields)} if fields else {}))

    def update(self, **fields: Any) -> None:
        self._bar.update(self._id, info=_fields(fields))


class BenchProgress:
    """Implements `drivepose.progress.Progress`; silent when `enabled` is False (then `log` is silent too)."""

    def __init__(self, enabled: bool = True):
        from rich.console import Console

        self.console = Console(stderr=True)
        self.enabled = enabled
        self._bar: Any = None
        self._depth = 0

    @contextlib.contextmanager
    def task(self, description: str, total: float | None = None) -> Iterator[Any]:
        if not self.enabled:
            yield _Null()
            return
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, \
            TimeRemainingColumn

        if self._bar is None:
            self._bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TimeElapsedColumn(), TimeRemainingColumn(), TextColumn("{task.fields[info]}"),
                                 console=self.console, transient=False)
            self._bar.start()
        bar = self._bar
        nested = self._depth > 0
        self._depth += 1
        task_id = bar.add_task(("  " if nested else "") + description, total=total, info="")
        try:
            yield _Row(bar, task_id)
        finally:
            self._depth -= 1
            if nested:
                bar.remove_task(task_id)
            if self._depth == 0:
                bar.stop()
                self._bar = None

    def log(self, message: str) -> None:
        if self.enabled:
            console = self._bar.console if self._bar is not None else self.console
            console.print(message, highlight=False, markup=False)


__all__ = ["BenchProgress"]
