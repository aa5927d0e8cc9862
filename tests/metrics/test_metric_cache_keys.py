"""The metric results' cache key (config hash) follows what changes a result, not how it is computed."""
from __future__ import annotations

import pytest

from drivepose.evaluation.runner import prepare_metrics


def hash_of(metric: str, *overrides: str) -> str:
    (pm,) = prepare_metrics([metric], None, [f"{metric}.{o}" for o in overrides])
    return pm.config_hash


@pytest.mark.parametrize("metric", ["reprojection", "track-length", "p2m", "prec"])
def test_colmap_threads_are_not_part_of_the_key(metric):
    assert hash_of(metric, "num_threads=1") == hash_of(metric, "num_threads=2") == hash_of(metric)
    assert hash_of(metric, "max_features=4096") != hash_of(metric)


@pytest.mark.parametrize("metric", ["psnr", "ssim", "lpips"])
def test_nvs_execution_options_are_not_part_of_the_key(metric):
    assert hash_of(metric, "execution.log_every=1", "execution.checkpoint_every=0", "device=cpu") == hash_of(metric)
    assert hash_of(metric, "iterations=7") != hash_of(metric)
