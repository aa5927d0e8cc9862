"""Shared fixtures: tiny synthetic scenes are generated once per session, never downloaded."""
from __future__ import annotations

import importlib
import os
import shutil
import sys
from pathlib import Path

import pytest

os.environ.setdefault("DRIVEPOSE_PROGRESS", "never")

pytest_plugins = ["bench_fixtures"]  # bench_plugins, small_scene, perturb (tests/bench_fixtures.py)


@pytest.fixture(scope="session")
def tiny_scene_master(tmp_path_factory) -> Path:
    """A `tiny` synthetic scene (seed 0). Treat as read-only; use `tiny_scene` to get a private copy."""
    from drivepose.progress import NullProgress
    from drivepose_adapters.synthetic import SyntheticAdapter

    out = tmp_path_factory.mktemp("synthetic") / "tiny"
    SyntheticAdapter(SyntheticAdapter.Config(preset="tiny", seed=0)).convert(None, None, out, NullProgress())
    return out


@pytest.fixture
def tiny_scene(tiny_scene_master, tmp_path) -> Path:
    """A private, writable copy of the tiny synthetic scene."""
    dst = tmp_path / "tiny"
    shutil.copytree(tiny_scene_master, dst, symlinks=True)
    return dst


@pytest.fixture
def benchmark_module(monkeypatch):
    """`load(name)` imports module `name` of benchmarks/ afresh (the folder is not a package; its modules import
    each other by plain name)."""
    folder = Path(__file__).resolve().parents[1] / "benchmarks"

    def load(name: str):
        monkeypatch.syspath_prepend(str(folder))
        sys.modules.pop(name, None)
        return importlib.import_module(name)

    return load
