"""The image downscale of the neural-field runs: the per-dataset defaults, the downscaled camera model, the
images and masks `SubsequenceData` loads, checkpoint keys, config checks and a short run at `images.downscale=2`."""
from __future__ import annotations

import math

import numpy as np
import pytest

from drivepose.downscale import PAPER_DOWNSCALE, default_downscale, resolve_downscale, scene_source, with_downscale
from drivepose.errors import ConfigError
from drivepose.geometry.camera import CameraModel

torch = pytest.importorskip("torch")

from progress_recorder import Recorder  # noqa: E402
from scene_helpers import SHORT_DEFAULT_SCHEDULE, configured, make_scene  # noqa: E402

from drivepose.downscale import downscale_rgb, downscale_valid  # noqa: E402
from drivepose.format.v1 import open_scene  # noqa: E402
from drivepose.nerf.checkpoint import run_key  # noqa: E402
from drivepose.nerf.data import SubsequenceData  # noqa: E402
from drivepose.nerf.session import whole_scene_subsequence  # noqa: E402

DISTORTION = {"k1": -0.3, "k2": 0.1, "p1": 1e-3, "p2": -2e-3, "k3": 0.0}


# --- the defaults ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dataset, moisst, soac", [("kitti360", 2, 4), ("nuscenes", 4, 6), ("pandaset", 4, 6),
                                                   ("waymo", 4, 6)])
def test_native_size_scenes_get_the_papers_factors(dataset, moisst, soac):
    source = {"adapter": dataset, "root": "/data", "config": {"downscale": 1}}
    assert default_downscale(source, "moisst") == moisst
    assert default_downscale(source, "soac") == soac


def test_dataset_shaped_synthetic_scenes_follow_their_dataset_and_image_scale():
    shaped = {"adapter": "synthetic", "preset": "waymo", "dataset": "waymo"}
    assert default_downscale(shaped, "moisst") == 4 and default_downscale(shaped, "soac") == 6
    assert default_downscale({**shaped, "image_scale": 0.5}, "moisst") == 2
    assert default_downscale({**shaped, "image_scale": 0.5}, "soac") == 3
    # 1/8 of KITTI-360's size: 2 * 0.125 and 4 * 0.125 round to at least 1
    small = {"adapter": "synthetic", "preset": "kitti360_tiny", "dataset": "kitti360", "image_scale": 0.125}
    assert default_downscale(small, "moisst") == default_downscale(small, "soac") == 1


def test_plain_presets_and_unknown_scenes_keep_their_images():
    for source in ({"adapter": "synthetic", "preset": "tiny", "seed": 0}, {"adapter": "synthetic", "preset": "wide"},
                   {"adapter": "scene_helpers"}, {}, {"adapter": "kitti360", "dataset": "elsewhere"}):
        for family in PAPER_DOWNSCALE:
            assert default_downscale(source, family) == 1, (source, family)


def test_a_convert_time_downscale_divides_the_papers_factor():
    kitti = {"adapter": "kitti360", "config": {"downscale": 2}}
    assert default_downscale(kitti, "moisst") == 1
    assert default_downscale(kitti, "soac") == 2
    nuscenes = {"adapter": "nuscenes", "config": {"downscale": 4}}
    assert default_downscale(nuscenes, "moisst") == 1
    assert default_downscale(nuscenes, "soac") == 2  # 6 / 4 = 1.5, rounded half up


def test_resolution_says_where_the_factor_comes_from():
    kitti = {"adapter": "kitti360"}
    d = resolve_downscale(None, kitti, "moisst")
    assert d.factor == 2 and d.describe() == "images at 1/2 (KITTI-360 default: the paper's MOISST factor)"
    assert resolve_downscale(3, kitti, "moisst").describe() == "images at 1/3 (images.downscale = 3)"
    tiny = resolve_downscale(None, {"adapter": "synthetic", "preset": "tiny"}, "soac")
    assert tiny.factor == 1 and tiny.describe().startswith("images at full size (")
    with pytest.raises(ValueError, match="family"):
        default_downscale(kitti, "nerfacto")
    assert with_downscale({"seed": 0, "images": {"downscale": None}}, 2) == {"seed": 0, "images": {"downscale": 2}}


def test_scene_source_reads_scene_json(tiny_scene_master):
    source = scene_source(open_scene(tiny_scene_master))
    assert source["adapter"] == "synthetic"
    assert default_downscale(source, "moisst") == default_downscale(source, "soac") == 1


# --- the camera model and the pixels -------------------------------------------------------------------------
@pytest.mark.parametrize("factor", [2, 3])
@pytest.mark.parametrize("distortion", [None, DISTORTION])
def test_downscaled_camera_projects_to_the_block_of_the_full_pixel(factor, distortion):
    K = np.array([[300.0, 0.5, 160.3], [0.0, 290.0, 99.7], [0.0, 0.0, 1.0]])
    full = CameraModel(321, 201, K, "opencv" if distortion else "pinhole", distortion)
    small = full.downscaled(factor)
    assert (small.width, small.height) == (321 // factor, 201 // factor)
    rng = np.random.default_rng(0)
    points = np.c_[rng.uniform(-3, 3, (200, 2)), rng.uniform(4, 30, 200)]
    uv_full, _ = full.project(points)
    uv_small, _ = small.project(points)
    # pixel centres at integers: block (c, r) covers pixels c*f .. c*f+f-1, its centre is at (c + 0.5) * f - 0.5
    np.testing.assert_allclose(uv_small, (uv_full + 0.5) / factor - 0.5, atol=1e-9)
    dirs = small.unproject(small.pixel_centers())
    np.testing.assert_allclose(full.project(dirs)[0], (small.pixel_centers() + 0.5) * factor - 0.5, atol=1e-6)
    assert full.downscaled(1) is full


def test_block_means_sit_at_the_downscaled_pixel_centres():
    # a ramp whose value is the column: each block's mean is the full-size column of the downscaled pixel's centre
    u = np.tile(np.arange(31, dtype=np.uint8), (7, 1))
    rgb = np.repeat(u[:, :, None], 3, axis=2)
    small = downscale_rgb(rgb, 3)
    assert small.shape == (2, 10, 3)
    np.testing.assert_array_equal(small[0, :, 0], (np.arange(10) + 0.5) * 3 - 0.5)


def test_a_dynamic_pixel_makes_its_whole_block_dynamic():
    valid = np.ones((7, 9), bool)
    valid[4, 5] = False
    small = downscale_valid(valid, 2)
    assert small.shape == (3, 4)
    assert not small[2, 2] and small.sum() == small.size - 1


@pytest.fixture(scope="module")
def masked_scene(tmp_path_factory):
    """Two 33 x 25 distorted cameras (odd sizes: the crop), the top-left 8 x 6 pixels masked dynamic."""
    path = make_scene(tmp_path_factory.mktemp("downscale") / "scene", n_frames=4, cameras=2, width=33, height=25,
                      masks=True, distortion=DISTORTION, points_per_scan=200)
    return open_scene(path)


def load(scene, factor: int) -> SubsequenceData:
    init = scene.pose_set("original")
    return SubsequenceData(scene, init, whole_scene_subsequence(init), scene.cameras(), scene.lidars(),
                           torch.device("cpu"), downscale=factor)


@pytest.mark.parametrize("factor", [2, 3])
def test_subsequence_data_loads_block_means_any_pooled_masks_and_their_cameras(masked_scene, factor):
    data = load(masked_scene, factor)
    h, w = 25 // factor, 33 // factor
    assert (data.H, data.W) == (h, w) and data.camera_size == [(h, w)] * 2
    images = data.images.view(data.n_images, h, w, 3).numpy()
    valid = data._valid_canvas.reshape(data.n_images, h, w)
    for k, (ci, frame) in enumerate(zip(data.image_sensor.numpy(), data.image_frame_index)):
        cam = data.cameras[ci]
        rgb = masked_scene.load_image(cam, int(frame))[: h * factor, : w * factor].astype(np.float64)
        blocks = rgb.reshape(h, factor, w, factor, 3).mean(axis=(1, 3))
        np.testing.assert_array_equal(images[k], np.round(blocks).astype(np.uint8))
        mask = masked_scene.load_mask(cam, int(frame))[: h * factor, : w * factor]
        np.testing.assert_array_equal(valid[k], ~mask.reshape(h, factor, w, factor).any(axis=(1, 3)))
    assert not valid[:, : math.ceil(6 / factor), : math.ceil(8 / factor)].any()  # a partly masked block is dynamic
    for ci, cam in enumerate(data.cameras):
        small = masked_scene.sensors[cam].camera.downscaled(factor)
        model = data.camera_models[ci]
        assert (model.width, model.height) == (w, h) and np.array_equal(model.K, small.K)
        dirs = data.camera_dirs[ci].double().numpy()
        uv_full, _ = masked_scene.sensors[cam].camera.project(dirs)
        np.testing.assert_allclose(uv_full, (small.pixel_centers() + 0.5) * factor - 0.5, atol=1e-3)


def test_factor_1_loads_the_stored_images_and_cameras(masked_scene):
    data = load(masked_scene, 1)
    assert (data.H, data.W) == (25, 33)
    frame = int(data.image_frame_index[0])
    cam = data.cameras[int(data.image_sensor[0])]
    np.testing.assert_array_equal(data.images.view(data.n_images, 25, 33, 3)[0].numpy(),
                                  masked_scene.load_image(cam, frame))
    assert np.array_equal(data.camera_models[0].K, masked_scene.sensors[data.cameras[0]].K)
    with pytest.raises(ValueError, match="downscale"):
        load(masked_scene, 0)


# --- configs, keys and a run ---------------------------------------------------------------------------------
def test_checkpoint_keys_hash_the_factor_used(masked_scene):
    from drivepose_optimizers.moisst import MoisstOptimizer

    init, subs = masked_scene.pose_set("original"), masked_scene.subsequences()
    default = MoisstOptimizer.Config()
    forced = configured(MoisstOptimizer.Config, images__downscale=2)
    assert run_key(default, init, subs, "s", 2) == run_key(forced, init, subs, "s", 2)
    assert run_key(default, init, subs, "s", 1) != run_key(default, init, subs, "s", 2)


def test_each_method_resolves_its_column_of_the_table(masked_scene):
    from drivepose_metrics.nvs import PsnrConfig
    from drivepose_metrics.nvs.fit import image_downscale
    from drivepose_optimizers.moisst import MoisstOptimizer
    from drivepose_optimizers.moisst.optimizer import MoisstRun
    from drivepose_optimizers.nerfacto import NerfactoOptimizer
    from drivepose_optimizers.nerfacto.optimizer import _Run as NerfactoRun
    from drivepose_optimizers.soac import SoacOptimizer
    from drivepose_optimizers.soac.optimizer import SoacRun

    scene = open_scene(masked_scene.path)
    scene.meta["source"] = {"adapter": "kitti360"}  # in memory only: a KITTI-360 scene at its native size
    init, subs = scene.pose_set("original"), scene.subsequences()
    moisst = MoisstRun(configured(MoisstOptimizer.Config, device="cpu"), scene, init, subs, None, Recorder())
    soac = SoacRun(configured(SoacOptimizer.Config, device="cpu"), scene, init, subs, None, Recorder())
    nerfacto = NerfactoRun(configured(NerfactoOptimizer.Config, device="cpu"), scene, init, subs, None, Recorder())
    assert (moisst.downscale.factor, soac.downscale.factor, nerfacto.downscale.factor) == (2, 4, 2)
    assert moisst.checkpointer.key != soac.checkpointer.key
    assert image_downscale(scene, PsnrConfig()).factor == 2
    forced = SoacRun(configured(SoacOptimizer.Config, device="cpu", images__downscale=1), scene, init, subs, None,
                     Recorder())
    assert forced.downscale.factor == 1 and forced.data(forced.subsequences[0]).W == 33


@pytest.mark.parametrize("plugin", ["moisst", "soac", "nerfacto", "psnr"])
def test_a_downscale_below_1_is_a_config_error(plugin):
    from drivepose.plugins import load_plugin

    kind = "metric" if plugin == "psnr" else "optimizer"
    cls = load_plugin(kind, plugin)
    with pytest.raises(ConfigError) as e:
        cls(configured(cls.Config, images__downscale=0))
    assert "images.downscale" in str(e.value.where) and "integer >= 1" in e.value.fix


def test_moisst_runs_at_half_size_and_says_so(tiny_scene_master):
    from drivepose_optimizers.moisst import MoisstOptimizer

    scene = open_scene(tiny_scene_master)
    init = scene.pose_set("original")
    progress = Recorder()
    # the photometric alignment projects into the downscaled images; refinement and acceptance cost most of the
    # time and read the same data
    settings = {**SHORT_DEFAULT_SCHEDULE, "refine__enabled": False, "acceptance__enabled": False}
    config = configured(MoisstOptimizer.Config, **settings, images__downscale=2, execution__subsequence_workers=1)
    result = MoisstOptimizer(config).run(scene, init, scene.subsequences(), None, progress)
    assert result.record["images"] == {"downscale": 2, "reason": "images.downscale = 2"}
    assert "moisst: images at 1/2 (images.downscale = 2)" in progress.logs
    for cam in scene.cameras():
        assert np.isfinite(result.pose_set.extrinsics[cam]).all()
    assert np.isfinite(result.pose_set.trajectory.T_world_from_x).all()


def test_nvs_fits_renders_and_scores_at_the_downscaled_size(tiny_scene_master, tmp_path):
    from drivepose_metrics.nvs import Psnr, PsnrConfig
    from drivepose_metrics.nvs.fit import fit_key

    scene = open_scene(tiny_scene_master)
    gt = scene.pose_set("ground_truth")
    fast = dict(iterations=8, camera_rays=256, lidar_rays=128, sampling__camera_samples=8,
                field__cell_sizes_m=[1.6, 0.4], field__plane_channels=4, field__hidden=16, device="cpu")
    config = configured(PsnrConfig, **fast, images__downscale=2)
    mv = Psnr(config).evaluate(scene, gt, None, tmp_path, Recorder())
    assert mv.value is not None and np.isfinite(mv.value)
    assert mv.details["image_downscale"] == 2
    cam = scene.cameras()[0]
    width, height = scene.sensors[cam].width, scene.sensors[cam].height
    npz = next((tmp_path / "_nvs").glob("renders-*.npz"))
    with np.load(npz) as z:
        assert tuple(z["sizes"][0]) == (height // 2, width // 2)
    assert fit_key(scene, gt, None, config) != fit_key(scene, gt, None, configured(PsnrConfig, **fast))
