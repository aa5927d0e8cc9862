"""A `Progress` for tests that records what a display would show (tests/test_relay.py and the Ray executor test in
tests/test_executors.py)."""
from __future__ import annotations

import contextlib


class Recorder:
    """A Progress that records what a display would show: rows opened/closed, their counts and fields, logs."""

    def __init__(self):
        self.rows: dict[int, dict] = {}
        self.logs: list[str] = []
        self._next = 0

    @contextlib.contextmanager
    def task(self, description, total=None):
        self._next += 1
        row = self.rows[self._next] = {"description": description, "total": total, "completed": 0.0,
                                       "fields": {}, "open": True}

        class Task:
            def advance(self, n=1, **fields):
                row["completed"] += n
                row["fields"].update(fields)

            def update(self, **fields):
                row["fields"].update(fields)

        try:
            yield Task()
        finally:
            row["open"] = False

    def log(self, message):
        self.logs.append(message)

    def described(self, text):
        return [r for r in self.rows.values() if text in r["description"]]
