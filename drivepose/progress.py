"""Progress reporting that plugins receive: rich bars on stderr in the CLI, silent in library use and tests.

```python
with progress.task("rendering", total=len(frames)) as task:
    for ...:
        task.advance(1, loss=0.12)   # extra fields show after the bar
```
"""
from __future__ import annotations

import contextlib
from typing import Any, Iterator, Protocol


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


def _format_fields(fields: dict[str, Any]) -> str:
    """`k=v ...` as rich text (escaped: a value is never read as markup)."""
    from rich.markup import escape

    parts = []
    for k, v in fields.items():
        parts.append(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}")
    return escape(" ".join(parts))


class _RichTask:
    def __init__(self, bar, task_id):
        self._bar = bar
        self._id = task_id

    def advance(self, n: float = 1, **fields: Any) -> None:
        self._bar.update(self._id, advance=n, **({"info": _format_fields(fields)} if fields else {}))

    def update(self, **fields: Any) -> None:
        self._bar.update(self._id, info=_format_fields(fields))


class RichProgress:
    """rich progress bars on stderr with elapsed time and ETA, all in one live display.

    rich allows one live display at a time, so a task opened inside another (a metric's bar inside a bench stage)
    becomes an extra, indented row of the same display and disappears when it ends; top-level rows stay.
    Messages (`log`) print above the bars.
    """

    def __init__(self, enabled: bool = True):
        from rich.console import Console

        self.console = Console(stderr=True)
        self.enabled = enabled
        self._bar = None
        self._depth = 0

    @contextlib.contextmanager
    def task(self, description: str, total: float | None = None) -> Iterator[Task]:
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
        """Messages print even when bars are off (stderr is not a terminal); `--json` runs get a NullProgress."""
        console = self._bar.console if self._bar is not None else self.console
        console.print(message, highlight=False, markup=False)
