"""The held-out acceptance test of the neural-field optimizers (drivepose/nerf/acceptance.py): a result is kept only
if it explains LiDAR points no photometric stage drew better than the input poses do."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from scene_helpers import configured  # noqa: E402

from drivepose.format.v1 import open_scene  # noqa: E402
from drivepose.geometry import se3  # noqa: E402
from drivepose.nerf.acceptance import block_z  # noqa: E402
from drivepose.nerf.photometric import _spread_points  # noqa: E402
from drivepose.progress import NullProgress  # noqa: E402
from drivepose_optimizers.moisst import MoisstOptimizer  # noqa: E402


@pytest.fixture(scope="module")
def scene(tiny_scene_master):
    return open_scene(tiny_scene_master)


def test_block_z_counts_scans_not_points():
    rng = np.random.default_rng(0)
    blocks = np.repeat(np.arange(40), 200)
    offset = rng.normal(0.0, 1.0, 40)[blocks]  # a shared error per scan: 40 samples, not 8000
    null = offset + rng.normal(0, 1, len(blocks))
    mean, z, n = block_z(null, blocks)
    assert n == 40 and abs(z) < 4
    naive_z = null.mean() / (null.std() / np.sqrt(len(null)))  # as if the 8000 points were independent
    assert abs(naive_z) > 3 * abs(z)
    _, z_better, _ = block_z(1.0 + offset + rng.normal(0, 1, len(blocks)), blocks)
    assert z_better > 3
    assert block_z(np.zeros(0), np.zeros(0, int)) == (0.0, 0.0, 0)


def test_held_out_draw_avoids_the_used_voxels():
    rng = np.random.default_rng(1)
    points = rng.uniform(0, 5, (20000, 3))
    times = rng.uniform(0, 2, 20000)
    used = _spread_points(points, times, 0.5, 1.0, 300, seed=0)
    held = _spread_points(points, times, 0.5, 1.0, 300, seed=1, exclude_rows=used)

    def keys(rows):
        return {tuple(k) for k in np.concatenate([np.floor(points[rows] / 0.5), np.floor(times[rows])[:, None]], 1)}

    assert len(held) == 300 and not keys(used) & keys(held)


def test_replayed_draws_are_the_photometric_stages_points(scene):
    from drivepose.nerf.acceptance import Draw, used_rows
    from drivepose.nerf.data import SubsequenceData
    from drivepose.nerf.model import occupancy_of
    from drivepose.nerf.photometric import PhotometricProblem, PhotometricSettings

    cfg = MoisstOptimizer.Config(device="cpu")
    data = SubsequenceData(scene, scene.pose_set("original"), scene.subsequences()[0], scene.cameras(),
                           scene.lidars(), torch.device("cpu"))
    settings = PhotometricSettings(max_points=2000, blur_px=(1.0,), max_surface_variation=0.02)
    stage0 = PhotometricProblem(data, occupancy_of(data, cfg), settings, seed=3)
    assert np.array_equal(used_rows(data, settings, [Draw(None, 2000, 3)]), np.unique(stage0.drawn))
    assert set(stage0.pick) <= set(stage0.drawn) and len(stage0.pick) > 1000  # the planar points of the draw
    held = PhotometricProblem(data, occupancy_of(data, cfg), settings, seed=4, exclude_rows=stage0.drawn)
    assert not set(held.drawn) & set(stage0.drawn) and len(held.drawn) == 2000


def _stage0_then_test(scene, init_name):
    """Stage 0 (the photometric alignment) alone, then the acceptance test: the cheapest real result."""
    from drivepose.nerf.result import run_result
    from drivepose.nerf.stages import TwoStageRun

    cfg = configured(MoisstOptimizer.Config, device="cpu", stage="calibration", photometric__iterations=160,
                     photometric__blur_px=[4.0, 2.0, 1.0], photometric__points=8000, acceptance__points=8000)
    init = scene.pose_set(init_name)
    run = TwoStageRun(cfg, scene, init, scene.subsequences(), None, NullProgress())
    torch.manual_seed(0)
    run.photometric_stage()
    run.acceptance_stage()
    return init, run_result(run, 1.0), run.state.records


@pytest.mark.slow
def test_a_real_improvement_is_kept_and_a_drift_from_exact_poses_is_not(scene):
    gt = scene.pose_set("ground_truth")
    init, result, records = _stage0_then_test(scene, "original")
    test = records["acceptance"]
    assert test["tested"] and test["accepted"] and test["z"] >= 3.0, test
    rot = [se3.relative_error(result.pose_set.extrinsics[c], gt.extrinsics[c])[0] for c in scene.cameras()]
    assert np.median(rot) < 1.0  # from 2 deg: the kept result is the improved one

    init, result, records = _stage0_then_test(scene, "ground_truth")
    test = records["acceptance"]
    assert test["tested"] and not test["accepted"], test
    moved = max(test["result_corrections"][c]["rot_deg"] for c in scene.cameras())
    assert moved > 0.0  # the alignment did move the exact extrinsics ...
    for s in init.extrinsics:  # ... and the run returns the input poses unchanged
        assert np.allclose(result.pose_set.extrinsics[s], init.extrinsics[s], atol=1e-12)
    assert result.pose_set.metadata["accepted"] is False
    assert result.record["extrinsic_corrections"][scene.cameras()[0]]["rot_deg"] == 0.0
