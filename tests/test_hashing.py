"""drivepose.hashing: one content hash for configs, pose sets, checkpoint keys, metric caches and file trees."""
from __future__ import annotations

import dataclasses
import enum
import subprocess
import sys
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest

from drivepose.config import config_hash
from drivepose.evaluation.runner import pose_set_hash
from drivepose.geometry import se3
from drivepose.hashing import content_hash, tree_hash
from drivepose.model import PoseSet, Subsequence, Trajectory

VALUE = {"b": [1, 2.5, "x", None, True], "a": {"nested": (3, 4)}, "c": np.arange(6, dtype=np.float32).reshape(2, 3)}


def _poses(n: int, dx: float = 0.0) -> np.ndarray:
    T = np.repeat(np.eye(4)[None], n, axis=0)
    T[:, 0, 3] = np.arange(n) + dx
    return T


def pose_set(name: str = "p", **changes) -> PoseSet:
    lidar = np.eye(4)
    camera = se3.from_rotvec_translation(np.array([0.0, 0.01, 0.0]), np.array([1.0, 0.0, 1.5]))
    parts = dict(name=name, reference_sensor="lidar", extrinsics={"lidar": lidar, "cam": camera},
                 trajectory=Trajectory(np.arange(4, dtype=np.int64) * 100, _poses(4)),
                 sensor_trajectories={"cam": Trajectory(np.arange(3, dtype=np.int64) * 100 + 50, _poses(3, 0.5))})
    parts.update(changes)
    return PoseSet(**parts)


def test_stable_across_processes():
    script = ("import numpy as np; from drivepose.hashing import content_hash; "
              "print(content_hash({'b': [1, 2.5, 'x', None, True], 'a': {'nested': (3, 4)}, "
              "'c': np.arange(6, dtype=np.float32).reshape(2, 3)}))")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout.strip()
    assert out == content_hash(VALUE)


def test_key_order_does_not_matter_but_list_order_does():
    assert content_hash({"a": 1, "b": {"x": 1, "y": 2}}) == content_hash({"b": {"y": 2, "x": 1}, "a": 1})
    assert content_hash([1, 2]) != content_hash([2, 1])
    assert content_hash({1, 2, 3}) == content_hash({3, 2, 1})


@pytest.mark.parametrize("a, b", [
    (1, "1"), (1, 1.0), (True, 1), (None, "None"), (["ab"], ["a", "b"]), ({"a": 1}, [["a", 1]]),
    ("x", Path("x")), (0.0, -0.0), ([], {}), (b"ab", "ab"), ({"a": None}, {}),
])
def test_values_of_different_type_or_structure_differ(a, b):
    assert content_hash(a) != content_hash(b)


def test_numpy_scalars_hash_as_python_values():
    assert content_hash(np.int64(3), np.float64(0.5), np.bool_(True)) == content_hash(3, 0.5, True)


def test_arrays_of_different_dtype_shape_or_values_differ():
    a = np.arange(6, dtype=np.float64)
    variants = [a.astype(np.float32), a.astype(np.int64), a.reshape(2, 3), a.reshape(3, 2), a + 1e-12, a[:5]]
    hashes = {content_hash(v) for v in [a, *variants]}
    assert len(hashes) == len(variants) + 1
    assert content_hash(a) == content_hash(a.copy()) == content_hash(a.reshape(2, 3).reshape(6))
    assert content_hash(np.asfortranarray(a.reshape(2, 3))) == content_hash(a.reshape(2, 3))
    assert content_hash(a.astype(">f8")) == content_hash(a)  # byte order is storage, not content
    assert content_hash(a) != content_hash(a.tolist())


def test_object_arrays_hash_their_items():
    assert content_hash(np.array(["a", None], dtype=object)) == content_hash(np.array(["a", None], dtype=object))
    assert content_hash(np.array(["a", None], dtype=object)) != content_hash(np.array(["b", None], dtype=object))


def test_dataclass_enum_and_path():
    class Mode(enum.Enum):
        FAST = "fast"

    @dataclasses.dataclass
    class Config:
        mode: Mode = Mode.FAST
        out: Path = Path("a/b")
        sizes: tuple[int, ...] = (1, 2)

    assert content_hash(Config()) == content_hash({"sizes": (1, 2), "out": Path("a/b"), "mode": "fast"})
    assert content_hash(Config()) != content_hash(Config(sizes=(1, 3)))


def test_unknown_types_are_refused():
    with pytest.raises(TypeError, match="cannot hash a builtins.object"):
        content_hash({"a": object()})


def test_length_and_parts():
    assert len(content_hash(1)) == 16 and len(content_hash(1, length=8)) == 8
    assert content_hash(1, length=8) == content_hash(1)[:8]
    assert len({content_hash("a", "b"), content_hash("b", "a"), content_hash(["a", "b"]), content_hash("ab")}) == 4


def test_pose_set_hash_ignores_name_and_metadata():
    assert content_hash(pose_set("a")) == content_hash(pose_set("b", metadata={"method": "x"}))
    assert pose_set_hash(pose_set()) == content_hash(pose_set())


def test_pose_set_hash_sees_every_part():
    base = pose_set()
    moved_camera = base.extrinsics["cam"].copy()
    moved_camera[1, 3] += 1e-9
    moved_rig = _poses(4)
    moved_rig[2, 2, 3] = 1e-9
    variants = [
        pose_set(reference_sensor="cam"),
        pose_set(extrinsics={"lidar": np.eye(4), "cam": moved_camera}),
        pose_set(extrinsics={"lidar": np.eye(4)}, sensor_trajectories={}),
        pose_set(trajectory=Trajectory(np.arange(4, dtype=np.int64) * 100, moved_rig)),
        pose_set(trajectory=Trajectory(np.arange(4, dtype=np.int64) * 101, _poses(4))),
        pose_set(sensor_trajectories={}),
        pose_set(sensor_trajectories={"cam": Trajectory(np.arange(3, dtype=np.int64) * 100 + 50, _poses(3, 0.6))}),
        pose_set(sensor_trajectories={"cam": Trajectory(np.arange(3, dtype=np.int64) * 100 + 51, _poses(3, 0.5))}),
        pose_set(sensor_trajectories={"lidar": Trajectory(np.arange(3, dtype=np.int64) * 100 + 50, _poses(3, 0.5))}),
    ]
    hashes = [content_hash(p) for p in [base, *variants]]
    assert len(set(hashes)) == len(hashes)


def test_pose_set_hash_ignores_the_dtype_of_its_inputs():
    as_float32 = {"lidar": np.eye(4, dtype=np.float32), "cam": pose_set().extrinsics["cam"]}
    assert content_hash(pose_set(extrinsics=as_float32)) == content_hash(pose_set())


def test_config_hash_is_content_hash_of_the_saved_values():
    @dataclasses.dataclass
    class Config:
        out: Path = Path("a")
        sizes: tuple[int, ...] = (1, 2)

    assert config_hash(Config()) == config_hash({"sizes": [1, 2], "out": "a"}) == content_hash(
        {"out": "a", "sizes": [1, 2]}, length=12)


def test_run_key_sees_sensor_trajectories_and_ignores_execution_fields():
    pytest.importorskip("torch")
    from drivepose.nerf.checkpoint import run_key
    from drivepose.nerf.config import ExecutionConfig, NerfConfig

    subs = [Subsequence("s0", 0, 300, 3.0, 0, 3)]
    config = NerfConfig(device="cpu")
    key = run_key(config, pose_set(), subs, "scene")
    executed_otherwise = dataclasses.replace(config, device="cuda", execution=ExecutionConfig(log_every=1))
    assert run_key(executed_otherwise, pose_set("x"), subs, "scene") == key
    assert run_key(config, pose_set(sensor_trajectories={}), subs, "scene") != key
    assert run_key(dataclasses.replace(config, seed=1), pose_set(), subs, "scene") != key
    assert run_key(config, pose_set(), [Subsequence("s0", 0, 200, 2.0, 0, 2)], "scene") != key
    assert run_key(config, pose_set(), subs, "other") != key


def test_run_key_of_a_config_dataclass_leaves_out_its_execution_fields():
    pytest.importorskip("torch")
    from drivepose.nerf.checkpoint import run_key

    @dataclasses.dataclass
    class Config:
        seed: int = 0
        threads: int = 1
        EXECUTION_FIELDS: ClassVar[tuple[str, ...]] = ("threads",)

    subs = [Subsequence("s0", 0, 300, 3.0, 0, 3)]
    key = run_key(Config(), pose_set(), subs, "scene")
    assert run_key(Config(threads=4), pose_set(), subs, "scene") == key != run_key(Config(seed=1), pose_set(), subs,
                                                                                       "scene")


def test_tree_hash(tmp_path):
    root = tmp_path / "tree"
    (root / "sub").mkdir(parents=True)
    (root / "a.txt").write_text("a")
    (root / "sub" / "b.bin").write_bytes(b"\x00\x01")
    first = tree_hash(root)
    assert tree_hash(root) == first and len(first) == 16
    (root / "sub" / "b.bin").write_bytes(b"\x00\x02")
    assert tree_hash(root) != first
    (root / "sub" / "b.bin").write_bytes(b"\x00\x01")
    assert tree_hash(root) == first
    (root / "sub" / "b.bin").rename(root / "sub" / "c.bin")
    assert tree_hash(root) != first
    (root / "sub" / "c.bin").rename(root / "sub" / "b.bin")
    (root / "empty").mkdir()
    assert tree_hash(root) != first
    assert tree_hash(tmp_path / "missing") != tree_hash(root / "empty")
    assert tree_hash(root / "a.txt") != tree_hash(root / "sub" / "b.bin")
