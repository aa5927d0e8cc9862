"""nuScenes metadata tables, read directly from `<dataroot>/<version>/*.json` (no devkit at run time).

Every table is a JSON list of records with a unique `token`; foreign keys are `*_token`. Only what is on disk is
used: the devkit's load-time fields (`sample_data.channel`, `sample.data`, `sample_annotation.category_name`, ...)
are derived here from the foreign keys. Quaternions are w, x, y, z; timestamps are integer microseconds.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from drivepose.errors import DriveposeError

REQUIRED = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "sample_annotation",
            "instance", "category", "attribute")
OPTIONAL = ("log",)


def root_fix(version: str) -> str:
    return f"pass the nuScenes dataroot: the folder holding {version}/, samples/ and sweeps/"


def list_versions(dataroot: Path) -> list[str]:
    if not Path(dataroot).is_dir():
        return []
    return sorted(p.name for p in Path(dataroot).iterdir() if (p / "scene.json").is_file())


def check_root(dataroot: Path, version: str) -> Path:
    dataroot = Path(dataroot)
    if not dataroot.is_dir():
        raise DriveposeError("nuScenes dataroot does not exist", str(dataroot), root_fix(version))
    table_dir = dataroot / version
    if not table_dir.is_dir():
        found = list_versions(dataroot)
        hint = f"--version {found[0]}" if found else root_fix(version)
        raise DriveposeError(f"not a nuScenes dataroot for {version}: {version}/ is missing"
                             + (f" (found {', '.join(found)})" if found else ""), str(dataroot), hint)
    return table_dir


class Tables:
    """Lazily loaded tables with token indexes; every error names the table file."""

    def __init__(self, dataroot: Path, version: str):
        self.dataroot = Path(dataroot)
        self.version = version
        self.dir = check_root(self.dataroot, version)
        self._tables: dict[str, list[dict]] = {}
        self._index: dict[str, dict[str, dict]] = {}

    def path(self, name: str) -> Path:
        return self.dir / f"{name}.json"

    def has(self, name: str) -> bool:
        return self.path(name).is_file()

    def __getitem__(self, name: str) -> list[dict]:
        if name not in self._tables:
            path = self.path(name)
            if not path.is_file():
                raise DriveposeError(f"table {name}.json is missing", str(path),
                                     f"restore the {self.version} metadata (re-extract the archive)")
            try:
                with open(path, "rb") as f:
                    data = json.load(f)
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                raise DriveposeError(f"corrupt table {name}.json: {e}", str(path), "re-extract the metadata") from None
            if not isinstance(data, list) or not all(isinstance(r, dict) and "token" in r for r in data):
                raise DriveposeError(f"table {name}.json is not a list of records with a token", str(path),
                                     "re-extract the metadata")
            self._tables[name] = data
        return self._tables[name]

    def index(self, name: str) -> dict[str, dict]:
        if name not in self._index:
            self._index[name] = {r["token"]: r for r in self[name]}
        return self._index[name]

    def get(self, name: str, token: str, referenced_by: str) -> dict:
        try:
            return self.index(name)[token]
        except KeyError:
            raise DriveposeError(f"token {token!r} (from {referenced_by}) is not in table {name}.json",
                                 str(self.path(name)), "the metadata is inconsistent: re-extract it") from None

    def field(self, record: dict, key: str, name: str) -> Any:
        try:
            return record[key]
        except KeyError:
            raise DriveposeError(f"record {record.get('token')!r} has no field {key!r}", str(self.path(name)),
                                 "re-extract the metadata") from None

    def load_required(self) -> None:
        for name in REQUIRED:
            self[name]
