"""`psnr`, `ssim`, `lpips` on the tiny synthetic scene: hold-out split, sensitivity, one shared fit, LPIPS paths."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("skimage")

from scene_helpers import configured

from drivepose import open_scene
from drivepose.geometry import se3
from drivepose.model import PoseSet, Subsequence
from drivepose.progress import NullProgress
from drivepose_metrics._cache import STATS
from drivepose_metrics.nvs import (
    Lpips,
    LpipsConfig,
    Psnr,
    PsnrConfig,
    Ssim,
    SsimConfig,
    scores,
)

# Small but enough for the field to fit the tiny scene's 96x64 images to ~21 dB on the whole scene: measured
# 21.3 dB (ground truth) vs 20.7 dB (2-degree shift); with 100 iterations of coarser cells the gap vanished
# (underfit fields do not tell pose sets apart).
FIT = dict(iterations=150, camera_rays=512, lidar_rays=256, sampling__camera_samples=16, sampling__far_m=30.0,
           device="cpu")
SHIFT_DEG = 2.0


def shifted(gt: PoseSet, scene, angle_deg: float, seed: int = 7) -> PoseSet:
    """Every camera extrinsic rotated by exactly `angle_deg` (LiDAR untouched)."""
    rng = np.random.default_rng(seed)
    ext = {s: T @ se3.random_perturbation(rng, angle_deg, 0.0) if scene.sensors[s].kind == "camera" else T.copy()
           for s, T in gt.extrinsics.items()}
    return PoseSet("shifted", gt.reference_sensor, ext, gt.trajectory, metadata={"test": "cameras rotated"})


@pytest.fixture(scope="module")
def scene(tiny_scene_master):
    return open_scene(tiny_scene_master)  # read-only: pose sets are passed as objects, never written


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    """One NVS cache for the module: each pose set is fitted once."""
    return tmp_path_factory.mktemp("nvs")


@pytest.fixture(scope="module")
def psnr_runs(scene, workdir):
    """psnr of ground truth and of the 2-degree shift on the whole tiny scene, with their wall times."""
    gt = scene.pose_set("ground_truth")
    out = {}
    for ps in (gt, shifted(gt, scene, SHIFT_DEG)):
        before = STATS["nvs_fit.computed"]
        t0 = time.perf_counter()
        mv = Psnr(configured(PsnrConfig, **FIT)).evaluate(scene, ps, None, workdir, NullProgress())
        out[ps.name] = (mv, time.perf_counter() - t0, STATS["nvs_fit.computed"] - before)
    return out


def test_split_holds_out_one_frame_in_two_per_camera(scene):
    import torch

    from drivepose.nerf.data import SubsequenceData
    from drivepose.nerf.holdout import HeldOutImages, split_per_camera

    # the bare split: per camera in time order, whatever the storage order
    sensor = np.array([1, 0, 1, 0, 1, 0, 1])
    stamps = np.array([30, 10, 10, 20, 20, 30, 40])
    train, held = split_per_camera(sensor, stamps)
    # camera 1 in time order: 2, 4, 0, 6 -> holds out 4, 6; camera 0: 1, 3, 5 -> holds out 3
    assert sorted(train) == [0, 1, 2, 5] and sorted(held) == [3, 4, 6]
    with pytest.raises(ValueError):
        split_per_camera(sensor, stamps, every=1)

    gt = scene.pose_set("ground_truth")
    sub = scene.subsequences()[0]
    data = SubsequenceData(scene, gt, sub, scene.cameras(), scene.lidars(), torch.device("cpu"))
    all_pixels = data.valid_pixels.clone()
    held = HeldOutImages(data)
    for ci, cam in enumerate(data.cameras):
        mine = np.flatnonzero(data.image_sensor.numpy() == ci)
        order = mine[np.argsort(data.image_timestamps_ns[mine])]
        assert list(order[1::2]) == [k for k in held.held_out if k in set(mine)], cam
        assert list(order[0::2]) == [k for k in held.train if k in set(mine)], cam
        assert held.per_camera(held.held_out)[cam] == len(order) // 2
    # training samples only come from training images; held-out pixels are kept for the scores
    image_of = (data.valid_pixels // (data.H * data.W)).numpy()
    assert set(image_of) == set(held.train.tolist())
    assert len(data.valid_pixels) < len(all_pixels)
    k = int(held.held_out[0])
    assert held.real(k).shape == (*held.size(k), 3) and held.static_mask(k).all()  # tiny has no moving objects


def test_ground_truth_scores_better_than_a_camera_shift(psnr_runs):
    gt, bad = psnr_runs["ground_truth"][0], psnr_runs["shifted"][0]
    assert gt.available and bad.available, (gt.reason, bad.reason)
    assert gt.unit == "dB" and 15.0 < gt.value < 40.0
    assert gt.value > bad.value + 0.2, f"ground truth {gt.value:.2f} dB, {SHIFT_DEG} deg shift {bad.value:.2f} dB"
    d = gt.details
    assert d["images_held_out"] == len(d["per_image"]) == d["images_scored"] > 0
    assert d["images_train"] + d["images_held_out"] == d["images"]
    assert set(d["per_camera"]) == set(d["held_out_per_camera"])
    # the field was fitted on the training frames only; it renders them at least as well as the held-out ones
    assert d["train_psnr_db"] > gt.value - 3.0


def test_the_three_metrics_share_one_fit(scene, workdir, psnr_runs):
    mv_psnr, psnr_s, fits = psnr_runs["ground_truth"]
    assert fits == 1 and mv_psnr.details["fit_cached"] is False
    gt = scene.pose_set("ground_truth")
    before = STATS.copy()
    t0 = time.perf_counter()
    mv_ssim = Ssim(configured(SsimConfig, **FIT)).evaluate(scene, gt, None, workdir, NullProgress())
    ssim_s = time.perf_counter() - t0
    assert STATS["nvs_fit.computed"] == before["nvs_fit.computed"]
    assert STATS["nvs_fit.reused"] == before["nvs_fit.reused"] + 1
    assert mv_ssim.details["fit_cached"] is True and 0.0 < mv_ssim.value <= 1.0
    assert ssim_s < 0.2 * psnr_s, (ssim_s, psnr_s)
    bad = Ssim(configured(SsimConfig, **FIT)).evaluate(
        scene, shifted(gt, scene, SHIFT_DEG), None, workdir, NullProgress())
    assert bad.details["fit_cached"] is True and bad.value < mv_ssim.value
    # LPIPS with a random backbone: no weights needed, a finite distance from the same renders
    mv = Lpips(configured(LpipsConfig, **FIT, backbone__pnet_rand=True)).evaluate(
        scene, gt, None, workdir, NullProgress())
    assert mv.available, mv.reason
    assert np.isfinite(mv.value) and mv.value > 0.0 and mv.details["fit_cached"] is True
    assert mv.details["lpips_pnet_rand"] is True
    assert STATS["nvs_fit.computed"] == before["nvs_fit.computed"]
    # another fit option is another fit (the key covers the fit fields)
    from drivepose_metrics.nvs.fit import fit_key

    assert (fit_key(scene, gt, None, configured(PsnrConfig, **{**FIT, "iterations": 201}))
            != fit_key(scene, gt, None, configured(LpipsConfig, **FIT, backbone__net="vgg")))
    assert (fit_key(scene, gt, None, configured(SsimConfig, **FIT))
            == fit_key(scene, gt, None, configured(LpipsConfig, **FIT, backbone__seed=3)))


def test_missing_lpips_weights_give_an_unavailable_result(scene, tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))  # an empty hub folder: no AlexNet weights
    before = STATS["nvs_fit.computed"]
    mv = Lpips(configured(LpipsConfig, **FIT)).evaluate(
        scene, scene.pose_set("ground_truth"), None, tmp_path, NullProgress())
    assert mv.value is None and not mv.available
    expected = tmp_path / "torch" / "hub" / "checkpoints" / "alexnet-owt-7be5be79.pth"
    assert str(expected) in mv.reason and "alexnet-owt-7be5be79.pth in $TORCH_HOME/hub/checkpoints" in mv.reason
    assert "backbone.pnet_rand" in mv.reason
    assert STATS["nvs_fit.computed"] == before  # it says so before paying for a fit


def test_lpips_unavailable_through_the_evaluation_runner(tiny_scene, monkeypatch, tmp_path):
    from drivepose.evaluation.runner import prepare_metrics, run_evaluation

    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    scene = open_scene(tiny_scene)
    metrics = prepare_metrics("lpips", overrides=[f"lpips.{k.replace('__', '.')}={v}" for k, v in FIT.items()])
    evaluation = run_evaluation(scene, "ground_truth", metrics, subsequences=scene.subsequences()[0].id,
                                progress=NullProgress())
    (result,) = evaluation.results
    assert result.value is None and "backbone weights missing" in result.reason


def test_too_few_images_to_hold_out(scene, tmp_path):
    gt = scene.pose_set("ground_truth")
    t = scene.frames(scene.cameras()[0]).timestamps_ns
    one_frame = Subsequence("one", int(t[3]) - 20_000_000, int(t[3]) + 20_000_000, 0.5, 0, 0)  # a frame per sensor
    mv = Psnr(configured(PsnrConfig, **FIT)).evaluate(scene, gt, one_frame, tmp_path, NullProgress())
    assert mv.value is None and "too few images to hold out" in mv.reason and "0 held-out" in mv.reason


def test_no_lidar_is_unavailable(tmp_path):
    from scene_helpers import make_scene

    scene = open_scene(make_scene(tmp_path / "nolidar", n_frames=4, cameras=1, lidar=False))
    mv = Psnr(configured(PsnrConfig, **FIT)).evaluate(
        scene, scene.pose_set("ground_truth"), None, tmp_path, NullProgress())
    assert mv.value is None and "no LiDAR" in mv.reason


def test_scores_ignore_dynamic_pixels():
    from skimage.metrics import structural_similarity

    rng = np.random.default_rng(0)
    real = rng.integers(0, 256, (40, 48, 3), dtype=np.uint8)
    rendered = np.clip(real.astype(int) + rng.integers(-20, 21, real.shape), 0, 255).astype(np.uint8)
    static = np.ones((40, 48), bool)
    static[5:15, 10:30] = False  # a "car"
    garbage = rendered.copy()
    garbage[~static] = 255 - real[~static]
    assert scores.psnr(garbage, real, static) == pytest.approx(scores.psnr(rendered, real, static))
    assert scores.psnr(garbage, real, np.ones_like(static)) < scores.psnr(rendered, real, static)
    assert scores.ssim(garbage, real, static) == pytest.approx(scores.ssim(rendered, real, static))
    # unmasked, the masked mean is exactly scikit-image's own
    full = np.ones_like(static)
    ref = structural_similarity(rendered / 255.0, real / 255.0, channel_axis=-1, data_range=1.0,
                                gaussian_weights=True, sigma=1.5, use_sample_covariance=False)
    assert scores.ssim(rendered, real, full) == pytest.approx(ref, abs=1e-9)
    seen = []

    def spatial(a, b):  # a stand-in LPIPS map: per-pixel absolute difference
        seen.append(a.copy())
        return np.abs(a.astype(float) - b.astype(float)).mean(-1)

    score = scores.lpips_scorer(spatial)
    assert score(garbage, real, static) == pytest.approx(score(rendered, real, static))
    assert (seen[0][~static] == real[~static]).all()  # the masked region is pasted from the real image


def test_protocol_options_are_checked():
    from drivepose.errors import ConfigError

    with pytest.raises(ConfigError, match="holdout_every"):
        Psnr(PsnrConfig(holdout_every=1))
    with pytest.raises(ConfigError, match="holdout_offset"):
        Ssim(SsimConfig(holdout_offset=2))
    with pytest.raises(ConfigError, match="iterations"):
        Lpips(LpipsConfig(iterations=0))


def test_lpips_backend_random_backbone_and_no_download(monkeypatch, tmp_path):
    from drivepose_metrics import lpips_backend

    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))  # no backbone weights anywhere
    fn = lpips_backend.load_lpips("alex", pnet_rand=True, spatial=True)
    assert callable(fn), fn
    a = np.random.default_rng(1).integers(0, 256, (64, 96, 3), dtype=np.uint8)
    dmap = fn(a, 255 - a)
    assert dmap.shape == (64, 96) and np.isfinite(dmap).all() and dmap.mean() > 0
    assert float(np.abs(fn(a, a)).max()) == 0.0
    # even with the local check bypassed, building the ImageNet backbone never downloads: it says why instead
    monkeypatch.setattr(lpips_backend, "unavailable_reason", lambda net, pnet_rand=False: None)
    reason = lpips_backend.load_lpips("alex")
    assert isinstance(reason, str) and "does not download at run time" in reason
