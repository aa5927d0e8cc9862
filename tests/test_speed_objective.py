"""`benchmarks/speed.py objective` measures one objective evaluation with its gradient, for stage 0 and for the
refinement (whose trajectory residuals get a gradient)."""
import pytest

pytest.importorskip("torch")


def test_the_objective_is_timed_for_stage_0_and_the_refinement(benchmark_module, tiny_scene_master):
    speed = benchmark_module("speed")
    for refinement in (False, True):
        numbers = speed.objective_seconds(tiny_scene_master, refinement, repeats=2)
        assert numbers["observations"] > 100
        assert 0 < numbers["s_per_evaluation"] < 60 and numbers["wall_s_per_evaluation"] > 0
