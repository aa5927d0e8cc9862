"""Helpers shared by subcommands: JSON output, progress, option parsing."""
from __future__ import annotations

import json
import sys
from typing import Any

import click


def emit_json(document: Any) -> None:
    """Print exactly one JSON document on stdout."""
    click.echo(json.dumps(document, indent=2, default=_default))


def _default(o: Any):
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    return str(o)


def progress(quiet: bool = False):
    """Rich progress bars on stderr when it is a terminal, plain progress lines otherwise (also under `--json`,
    whose document goes to stdout); `quiet` or `DRIVEPOSE_PROGRESS=never` shows none, `always` forces the bars."""
    import os

    from drivepose.progress import NullProgress, RichProgress

    mode = os.environ.get("DRIVEPOSE_PROGRESS", "auto")
    if quiet or mode == "never":
        return NullProgress()
    return RichProgress(enabled=mode == "always" or sys.stderr.isatty())
