"""Atomic writes keep the user's umask: files get `0o666 & ~umask` and folders `0o777 & ~umask`, as a plain
`open()` / `mkdir()` would give them, for scenes and exports alike."""
from __future__ import annotations

import contextlib
import os
import stat
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from drivepose import atomic
from drivepose.cli.main import cli

UMASKS = [0o022, 0o077]


@contextlib.contextmanager
def umask_set_to(value: int):
    """The process umask is `value` inside the block and what it was after."""
    old = os.umask(value)
    try:
        yield value
    finally:
        os.umask(old)


@pytest.fixture(params=UMASKS, ids=lambda m: f"umask{m:04o}")
def umask(request):
    with umask_set_to(request.param) as value:
        yield value


def mode(path: Path) -> int:
    return stat.S_IMODE(os.lstat(path).st_mode)


def assert_tree_modes(root: Path, umask: int) -> int:
    """Every file and folder under `root` (symlinks aside) has the plain-open/mkdir mode; returns how many."""
    checked = 0
    for path in [root, *root.rglob("*")]:
        if path.is_symlink():
            continue
        expected = (0o777 if path.is_dir() else 0o666) & ~umask
        assert mode(path) == expected, f"{path.relative_to(root.parent)}: {mode(path):04o} != {expected:04o}"
        checked += 1
    return checked


def test_current_umask_reads_without_changing_it(umask):
    assert atomic.current_umask() == umask
    assert atomic.file_mode() == 0o666 & ~umask and atomic.directory_mode() == 0o777 & ~umask
    assert os.umask(umask) == umask  # still in place


def test_written_files_get_the_plain_open_mode(tmp_path, umask):
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    atomic.write_text(tmp_path / "a.txt", "text")
    atomic.write_bytes(tmp_path / "b.bin", b"\0\1")
    atomic.write_json(tmp_path / "c.json", {"k": 1})
    atomic.write_npy(tmp_path / "d.npy", np.zeros(3))
    atomic.write_npz(tmp_path / "e.npz", x=np.zeros(3))
    with atomic.atomic_path(tmp_path / "f.dat") as tmp:
        tmp.write_bytes(b"f")
    for name in ["a.txt", "b.bin", "c.json", "d.npy", "e.npz", "f.dat"]:
        assert mode(tmp_path / name) == mode(plain) == 0o666 & ~umask, name


def test_rewriting_a_file_takes_the_current_umask(tmp_path, umask):
    target = tmp_path / "a.txt"
    atomic.write_text(target, "first")
    os.chmod(target, 0o600)
    atomic.write_text(target, "second")
    assert target.read_text() == "second" and mode(target) == 0o666 & ~umask


def test_atomic_directory_gets_the_plain_mkdir_mode(tmp_path, umask):
    plain = tmp_path / "plain"
    plain.mkdir()
    with atomic.atomic_directory(tmp_path / "built") as tmp:
        assert mode(tmp) == 0o777 & ~umask  # already while it is built
        (tmp / "sub").mkdir()
        atomic.write_text(tmp / "sub" / "x.txt", "x")
    assert mode(tmp_path / "built") == mode(plain)
    assert assert_tree_modes(tmp_path / "built", umask) == 3
    with atomic.atomic_directory(tmp_path / "built", overwrite=True) as tmp:
        atomic.write_text(tmp / "y.txt", "y")
    assert assert_tree_modes(tmp_path / "built", umask) == 2


def test_synthetic_scene_and_its_tum_export_are_readable_under_umask_0022(tmp_path):
    from drivepose.testing import tiny_scene

    with umask_set_to(0o022):
        scene = tiny_scene(tmp_path / "tiny")
        assert assert_tree_modes(scene, 0o022) > 20
        assert mode(scene / "scene.json") == 0o644 and mode(scene / "sensors") == 0o755
        out = tmp_path / "tum"
        out.mkdir()
        result = CliRunner().invoke(cli, ["export", str(scene), "--poses", "ground_truth", "--format", "tum",
                                          "--out", str(out)])
        assert result.exit_code == 0, result.output
        assert assert_tree_modes(out, 0o022) >= 2


def test_scene_and_nerfstudio_export_keep_umask_0077(tmp_path):
    from drivepose.testing import minimal_scene

    with umask_set_to(0o077):
        scene = minimal_scene(tmp_path / "minimal")
        assert assert_tree_modes(scene, 0o077) > 10
        out = tmp_path / "ns"
        out.mkdir()
        result = CliRunner().invoke(cli, ["export", str(scene), "--format", "nerfstudio", "--out", str(out)])
        assert result.exit_code == 0, result.output
        assert mode(out / "transforms.json") == 0o600
        assert assert_tree_modes(out, 0o077) >= 3


def test_a_fresh_export_folder_gets_the_plain_mkdir_mode(tmp_path):
    from drivepose.testing import minimal_scene

    with umask_set_to(0o022):
        scene = minimal_scene(tmp_path / "minimal", subsequences=False)
        result = CliRunner().invoke(cli, ["export", str(scene), "--format", "tum", "--out", str(tmp_path / "tum")])
        assert result.exit_code == 0, result.output
        assert mode(tmp_path / "tum") == 0o755


def test_umask_without_proc(umask, monkeypatch):
    import builtins

    real_open = builtins.open

    def no_proc(path, *args, **kwargs):
        if str(path).startswith("/proc/"):
            raise FileNotFoundError(path)
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", no_proc)
    assert atomic.current_umask() == umask
    assert os.umask(umask) == umask  # restored
