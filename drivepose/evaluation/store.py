"""Where evaluation writes: one folder per scene holding its `cache/` and `results/` (the evaluation runner's
layout), and the bench's default output `bench/`.

By default that folder is the scene itself. With a cache folder (`--cache-dir DIR` of `evaluate`, `bench` and
`demo`, or the environment variable `DRIVEPOSE_CACHE_DIR`), it is `DIR/<scene name>-<scene id>/`, and the scene
is only read, so a read-only dataset can be scored. The scene id hashes the scene's `scene.json` (its name,
sensors, source) and the time it was written: two scenes of one name get two folders, a reconverted scene gets a
fresh one, and moving or copying a scene with its file times keeps its folder. Nothing in the folder depends on
where it is (results are found by their content keys), so moving `DIR` loses nothing.
"""
from __future__ import annotations

import errno
import hashlib
import json
import os
import re
from pathlib import Path

from ..errors import DriveposeError

CACHE_DIR_ENV = "DRIVEPOSE_CACHE_DIR"
IN_SCENE = ""  # the `cache_dir` that keeps the store in the scene, whatever the environment says
SCENE_ID_LENGTH = 12
_UNSAFE = re.compile(r"[^A-Za-z0-9_.\-]+")
_READ_ONLY_ERRNOS = {errno.EACCES, errno.EPERM, errno.EROFS}


def resolve_cache_dir(cache_dir: str | os.PathLike | None = None) -> Path | None:
    """The cache folder, absolute: `cache_dir`, else `$DRIVEPOSE_CACHE_DIR`; None for none (the scene keeps its
    own store), also when the chosen value is `IN_SCENE` (the empty string)."""
    chosen = os.environ.get(CACHE_DIR_ENV, IN_SCENE) if cache_dir is None else cache_dir
    return None if str(chosen) == IN_SCENE else Path(chosen).expanduser().resolve()


def scene_id(scene_path: str | os.PathLike) -> str:
    """`<scene name>-<hash>`: the folder name of a scene in a cache folder (see the module docstring)."""
    meta_path = Path(scene_path) / "scene.json"
    try:
        data = meta_path.read_bytes()
        written_ns = meta_path.stat().st_mtime_ns
        name = json.loads(data).get("name") or Path(scene_path).name
    except (OSError, ValueError, AttributeError) as e:
        raise DriveposeError(f"cannot read the scene description ({e})", str(meta_path),
                             "give a scene folder (drivepose convert writes one)") from None
    digest = hashlib.sha256(data + b"\0" + str(written_ns).encode()).hexdigest()[:SCENE_ID_LENGTH]
    return f"{_UNSAFE.sub('_', str(name)).strip('._') or 'scene'}-{digest}"


def scene_store(scene_path: str | os.PathLike, cache_dir: str | os.PathLike | None = None) -> Path:
    """The folder that holds the scene's `cache/` and `results/`: `<cache dir>/<scene id>` with a cache folder
    (`cache_dir`, else `$DRIVEPOSE_CACHE_DIR`), else the scene folder."""
    root = resolve_cache_dir(cache_dir)
    return Path(scene_path) if root is None else root / scene_id(scene_path)


def is_read_only_error(error: OSError) -> bool:
    return error.errno in _READ_ONLY_ERRNOS


def read_only_error(path: str | os.PathLike, error: OSError, in_scene: bool) -> DriveposeError:
    """The one-line error for a store that cannot be written (a read-only scene without a cache folder, or a
    read-only cache folder)."""
    fix = (f"pass --cache-dir DIR (or set {CACHE_DIR_ENV}) to keep caches and results outside the scene"
           if in_scene else "choose a writable --cache-dir")
    return DriveposeError(f"cannot write the evaluation cache ({error.strerror})", str(path), fix)


__all__ = ["CACHE_DIR_ENV", "IN_SCENE", "resolve_cache_dir", "scene_id", "scene_store", "is_read_only_error",
           "read_only_error"]
