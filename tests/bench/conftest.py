"""Fixtures of the bench tests (defined in bench_fixtures.py, which the executor tests in tests/ load too)."""
from bench_fixtures import bench_plugins, perturb, small_scene

__all__ = ["bench_plugins", "perturb", "small_scene"]
