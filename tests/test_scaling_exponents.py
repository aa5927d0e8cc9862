"""benchmarks/scaling.py's exponents: the growing part's exponent sees through a fixed cost."""
from __future__ import annotations

import pytest


@pytest.fixture
def scaling(benchmark_module):
    return benchmark_module("scaling")


@pytest.mark.parametrize("b", [0.5, 1.0, 2.0])
def test_the_growing_part_keeps_its_exponent_under_a_fixed_cost(scaling, b):
    sizes = [1.0, 2.0, 4.0]
    times = [20.0 + 30.0 * s ** b for s in sizes]
    assert scaling.growth_exponent(sizes, times) == pytest.approx(b)
    assert scaling.exponent(sizes, times) < 0.9 * b  # the log-log fit reads the fixed cost as flatness


def test_the_growing_part_needs_three_sizes_in_one_ratio_and_growth(scaling):
    assert scaling.growth_exponent([1.0, 2.0], [1.0, 2.0]) is None
    assert scaling.growth_exponent([1.0, 2.0, 3.0], [1.0, 2.0, 3.0]) is None
    assert scaling.growth_exponent([1.0, 2.0, 4.0], [5.0, 4.0, 6.0]) is None
    assert scaling.growth_exponent([0.25, 0.5, 1.0], [10.0, 13.0, 19.0]) == pytest.approx(1.0)
    assert scaling.growth_exponent([1.0, 2.0, 4.0], [58.0, 59.0, 60.0]) is None  # flat: the ratio would be noise
