"""Atomic writes: write into a temporary sibling, fsync, then rename over the target.

An interrupted process therefore leaves either the previous file or the new one, never half of one. The temporary
file or folder gets the mode a plain `open()` / `mkdir()` would give it under the user's umask (`mkstemp` and
`mkdtemp` alone would make every output readable by its owner only).
"""
from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import shutil
import tempfile
import threading
from pathlib import Path
from typing import Any, Iterator

import numpy as np

_UMASK_LOCK = threading.Lock()


def current_umask() -> int:
    """The process umask, read without changing it where /proc tells it, else by setting and restoring it under a
    lock; the transient value is the strictest one, so a file another thread creates meanwhile is never more open
    than intended."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    with _UMASK_LOCK:
        old = os.umask(0o077)
        os.umask(old)
    return old


def file_mode() -> int:
    """The mode `open(path, "w")` gives a new file."""
    return 0o666 & ~current_umask()


def directory_mode() -> int:
    """The mode `Path.mkdir()` gives a new folder."""
    return 0o777 & ~current_umask()


def make_temporary_directory(parent: str | os.PathLike, prefix: str) -> Path:
    """`tempfile.mkdtemp` in `parent`, with the mode a plain `mkdir` gives (for folders renamed into place)."""
    tmp = Path(tempfile.mkdtemp(prefix=prefix, dir=parent))
    os.chmod(tmp, directory_mode())
    return tmp


@contextlib.contextmanager
def atomic_path(target: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; on success it replaces `target`."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        os.fchmod(fd, file_mode())
    finally:
        os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp_path, target)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_bytes(target: str | os.PathLike, data: bytes) -> None:
    with atomic_path(target) as tmp:
        tmp.write_bytes(data)


def write_text(target: str | os.PathLike, text: str) -> None:
    write_bytes(target, text.encode("utf-8"))


def write_json(target: str | os.PathLike, obj: Any) -> None:
    write_text(target, json.dumps(obj, indent=2, sort_keys=False, allow_nan=False) + "\n")


def write_npy(target: str | os.PathLike, array: np.ndarray) -> None:
    buf = io.BytesIO()
    np.save(buf, np.asarray(array), allow_pickle=False)
    write_bytes(target, buf.getvalue())


def write_npz(target: str | os.PathLike, **arrays: np.ndarray) -> None:
    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
    write_bytes(target, buf.getvalue())


@contextlib.contextmanager
def atomic_directory(target: str | os.PathLike, overwrite: bool = False) -> Iterator[Path]:
    """Build a whole directory in a temporary sibling and rename it into place when the block succeeds.

    An interrupted build leaves only a `.name.partial-*` folder, which never opens as a valid scene. Writers of one
    target at once (two benches writing pose set `selected`) each put a complete folder in place; the last one stays.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = make_temporary_directory(target.parent, prefix=f".{target.name}.partial-")
    try:
        yield tmp
        _rename_into_place(tmp, target, overwrite)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def _rename_into_place(tmp: Path, target: Path, overwrite: bool, attempts: int = 100) -> None:
    """`os.replace(tmp, target)`; an existing `target`, when `overwrite`, is swapped with `tmp` in one step (moved
    aside first where the system cannot swap). Never checks and then acts: another writer may put its folder in
    place or move it away between any two steps, so a failed rename is retried."""
    if target.exists() and not overwrite:
        raise FileExistsError(target)
    trash = target.with_name(tmp.name.replace(".partial-", ".old-", 1))
    for _ in range(attempts):
        try:
            os.replace(tmp, target)  # succeeds where target is absent (or an empty folder)
            return
        except OSError as e:
            if e.errno not in (errno.ENOTEMPTY, errno.EEXIST):
                raise
        if not overwrite:
            raise FileExistsError(target)
        swapped = _exchange(tmp, target)
        if swapped:  # tmp now holds the old folder, which the caller removes
            return
        if swapped is None:  # no atomic exchange here: move the old folder aside, then rename (a short gap)
            try:
                os.replace(target, trash)
            except FileNotFoundError:  # another writer moved it away meanwhile: try again
                continue
            shutil.rmtree(trash, ignore_errors=True)
    raise OSError(errno.EBUSY, f"could not rename {tmp} into place: other writers kept replacing it", str(target))


def _exchange(a: Path, b: Path) -> bool | None:
    """Swap two existing paths in one step (Linux `renameat2(RENAME_EXCHANGE)`), so a replaced folder is never
    missing, even to a process killed mid-swap. False when `b` vanished meanwhile; None where unsupported."""
    import ctypes

    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return None
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    if ctypes.get_errno() == errno.ENOENT:
        return False
    return None  # EINVAL / ENOSYS: the file system or kernel cannot exchange


def replace_directory(source: str | os.PathLike, target: str | os.PathLike) -> None:
    """Rename the complete folder `source` over `target` (existing or not) the way `atomic_directory` does."""
    _rename_into_place(Path(source), Path(target), overwrite=True)
    shutil.rmtree(source, ignore_errors=True)  # the old folder, after a swap
