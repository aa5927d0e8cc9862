"""The benchmarks' results file (benchmarks/_common.py `Results`): two processes sharing one file keep each other's
entries."""
from __future__ import annotations

import json
from pathlib import Path

import pytest


@pytest.fixture
def Results(benchmark_module):
    return benchmark_module("_common").Results


def stored(path: Path) -> list[tuple[int, int]]:
    return [(e["config"]["k"], e["numbers"]["v"]) for e in json.loads(path.read_text())["entries"]]


def test_two_writers_of_one_results_file_keep_each_others_entries(Results, tmp_path):
    path = tmp_path / "results.json"
    first = Results(path, "demo")
    first.put({"k": 0}, {"v": 0})
    second = Results(path, "demo")  # reads entry 0, then both write
    first.put({"k": 1}, {"v": 1})
    second.put({"k": 2}, {"v": 2})
    first.put({"k": 3}, {"v": 3})
    assert stored(path) == [(0, 0), (1, 1), (2, 2), (3, 3)]
    second.put({"k": 0}, {"v": 10})  # a new measurement of entry 0 replaces it in place
    first.put({"k": 4}, {"v": 4})  # and the other writer does not put back its older one
    assert stored(path) == [(0, 10), (1, 1), (2, 2), (3, 3), (4, 4)]
    assert Results(path, "demo").find({"k": 2})["numbers"] == {"v": 2}


def test_a_results_file_of_another_benchmark_is_refused(Results, tmp_path):
    path = tmp_path / "results.json"
    Results(path, "demo").put({"k": 0}, {"v": 0})
    with pytest.raises(SystemExit, match="holds results of 'demo'"):
        Results(path, "other")
