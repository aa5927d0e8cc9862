"""Where the triangulation/mesh metrics keep their shared caches, how entries are keyed, and cache counters.

The evaluation runner gives each metric its own `workdir`, `STORE/cache/metrics/<metric>/`, where STORE is the
scene folder or, with a cache folder (`--cache-dir DIR`, `DRIVEPOSE_CACHE_DIR`), `DIR/<scene name>-<id>/`
(`drivepose.evaluation.store` decides). `reprojection`, `track-length`, `p2m` and `prec` share one computation, so
when `workdir` has that layout the cache lives next to the metrics' folders, in `STORE/cache/metrics/_geometry/`;
any other `workdir` (a test's temporary folder, the conformance kit) keeps its own cache inside itself. No entry
records where it is, so a moved STORE is reused as it is.

Several processes (the bench's workers) may fill one cache at once: an entry that is expensive to build is built
under `exclusive(lock)`, an inter-process file lock (the `filelock` package), and checked again once the lock is
held, so it is built exactly once and nobody reads it while it is being replaced.
"""
from __future__ import annotations

import contextlib
import dataclasses
from collections import Counter
from pathlib import Path
from typing import Any, Iterable, Iterator

from drivepose.hashing import content_hash

SHARED_DIR = "_geometry"
CACHE_VERSION = 1

# How often each cached step was computed or reused in this process, e.g. STATS["features.computed"].
# Tests assert cache hits with it; the metrics also report `*_cached` in their details.
STATS: Counter = Counter()


def cache_root(workdir: Path, shared_dir: str = SHARED_DIR) -> Path:
    """`STORE/cache/metrics/<shared_dir>` beside the runner's per-metric workdirs, else `<workdir>/<shared_dir>`."""
    workdir = Path(workdir)
    if workdir.parent.name == "metrics" and workdir.parent.parent.name == "cache":
        root = workdir.parent / shared_dir
    else:
        root = workdir / shared_dir
    root.mkdir(parents=True, exist_ok=True)
    return root


def subset(config: Any, fields: Iterable[str]) -> dict[str, Any]:
    values = dataclasses.asdict(config)
    return {f: values[f] for f in fields}


def digest(*parts: Any, length: int = 16) -> str:
    """A cache key: `drivepose.hashing.content_hash` of the parts (plain values, arrays, paths, pose sets)."""
    return content_hash(*parts, length=length)


@contextlib.contextmanager
def exclusive(lock_path: Path) -> Iterator[None]:
    """Hold the inter-process lock `lock_path` (created if missing; never deleted: removing a lock file that
    another process waits on would let two holders in)."""
    from filelock import FileLock

    lock_path = Path(lock_path)
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(lock_path)):
        yield
