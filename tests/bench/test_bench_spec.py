"""The benchmark file: resolution of paths, metrics, optimizers, datasets; validation messages; round trip."""
from __future__ import annotations

import textwrap

import pytest
import yaml

from drivepose.bench.spec import flatten_options, load_bench_file
from drivepose.errors import ConfigError


def write(tmp_path, text: str):
    path = tmp_path / "sub" / "b.yaml"
    path.parent.mkdir(exist_ok=True)
    path.write_text(textwrap.dedent(text))
    return path


def test_file_is_resolved_relative_to_itself(tmp_path):
    path = write(tmp_path, """
        scenes: [../scenes/a]
        datasets:
          - adapter: kitti360
            source: /data/K360
            scene_names: [drive_0]
            config: {cameras: [image_00], downscale: 2}
            subsequence_preset: kitti360
        optimizers:
          - method: kiss-icp
            config: {anchor: smooth, anchor_window_s: 0.2}
            overrides: [threads=1]
          - method: moisst
            name: moisst-fast
            config_file: moisst.yaml
        metrics:
          p2m: {labelling: carving, lidar_max_depth_m: 20}
          reprojection:
        subsequences: ["000"]
    """)
    spec = load_bench_file(path)
    base = path.parent
    assert spec.name == "b" and spec.out == base / "b-bench" and spec.source_file == path
    scenes, k360 = spec.datasets
    assert scenes.name == "scenes" and scenes.scenes == [(tmp_path / "scenes" / "a").resolve()]
    assert k360.name == "kitti360" and k360.root == base / "b-bench" / "scenes" / "kitti360"
    assert k360.adapter_overrides == ["cameras=[image_00]", "downscale=2", "subsequence_preset=kitti360"]
    assert [(o.name, o.method) for o in spec.optimizers] == [("kiss-icp", "kiss-icp"), ("moisst-fast", "moisst")]
    assert spec.optimizers[0].overrides == ["anchor=smooth", "anchor_window_s=0.2", "threads=1"]
    assert spec.optimizers[1].config_file == base / "moisst.yaml"
    assert spec.metrics == ["p2m", "reprojection"]
    assert spec.metric_overrides == ["p2m.labelling=carving", "p2m.lidar_max_depth_m=20"]
    assert spec.poses == ["original"] and spec.subsequences == ["000"]
    # --out moves the outputs, not the converted scenes
    assert load_bench_file(path, out=tmp_path / "o").datasets[1].root == k360.root
    # the saved form reads back to the same spec
    saved = tmp_path / "saved.yaml"
    saved.write_text(yaml.safe_dump({"drivepose_version": "x", "config": spec.to_file_dict()}))
    again = load_bench_file(saved)
    assert again.to_dict() | {"source_file": None} == spec.to_dict() | {"source_file": None}


@pytest.mark.parametrize("text, message", [
    ("scenes: [a]\nmetricz: all\n", "unknown config key 'metricz'"),
    ("name: x\n", "has no scenes"),
    ("datasets:\n  - name: d\n", "needs `scenes`"),
    ("datasets:\n  - {scenes: [a], adapter: synthetic}\n", "not both"),
    ("datasets:\n  - {scenes: [a], subsequence_preset: kitti360}\n", "applies when converting"),
    ("datasets:\n  - {name: d, scenes: [a]}\n  - {name: d, scenes: [b]}\n", "two datasets are named 'd'"),
    ("scenes: [a]\noptimizers:\n  - {name: x}\n", "optimizers[0].method' of OptimizerFileEntry is required"),
    ("scenes: [a]\noptimizers:\n  - {method: m}\n  - {method: m}\n", "two optimizer entries write pose set 'm'"),
    ("scenes: [a]\noptimizers:\n  - {method: m, name: original}\n", "cannot write pose set 'original'"),
    ("scenes: [a]\nmetrics: 3\n", "metrics must be"),
    ("scenes: [a]\ntrue_error: relative\n", "true_error"),
    ("scenes: [a]\nselect_rule: best\n", "select_rule must be one of majority, borda, spread, family"),
    ("scenes: [a]\nclose_tolerance: 2\n", "close_tolerance must be in [0, 1)"),
])
def test_invalid_files_name_the_problem(tmp_path, text, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]").replace(".", r"\.")
                       .replace("(", r"\(").replace(")", r"\)")):
        load_bench_file(write(tmp_path, text))


def test_flatten_options():
    assert flatten_options("m", {"a": {"b": 1, "c": [1, 2]}, "d": "true", "e": None, "f": 0.5}) == \
        ["m.a.b=1", "m.a.c=[1, 2]", "m.d=true", "m.e=null", "m.f=0.5"]
