"""Cameras of different sizes in one `SubsequenceData`: the images are stacked in one canvas as wide as the widest
camera, each in its own camera's rows (drivepose/nerf/data.py), and everything that reads pixels (sampling, the
blurred levels, the photometric atlas, the hold-out split) finds each image's own pixels."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from scene_helpers import make_scene  # noqa: E402

from drivepose.format.v1 import open_scene  # noqa: E402
from drivepose.nerf.data import SubsequenceData, blur_images  # noqa: E402
from drivepose.nerf.holdout import HeldOutImages  # noqa: E402
from drivepose.nerf.session import whole_scene_subsequence  # noqa: E402

SIZES = {"cam_0": (32, 24), "cam_1": (20, 14)}  # (width, height)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    path = make_scene(tmp_path_factory.mktemp("canvas") / "scene", n_frames=4, cameras=2, masks=True, sizes=SIZES,
                      points_per_scan=200)
    return open_scene(path)


def load(scene) -> SubsequenceData:
    init = scene.pose_set("original")
    return SubsequenceData(scene, init, whole_scene_subsequence(init), scene.cameras(), scene.lidars(),
                           torch.device("cpu"))


def test_each_image_has_its_cameras_rows_and_no_padding_below_it(scene):
    data = load(scene)
    heights = [SIZES[data.cameras[int(c)]][1] for c in data.image_sensor]
    assert data.W == 32 and data.canvas_rows == sum(heights) == 4 * 24 + 4 * 14
    assert len(data.images) == data.canvas_rows * data.W  # padding every image to 32 x 24 would be 8 * 24 rows
    for k, (ci, frame) in enumerate(zip(data.image_sensor.numpy(), data.image_frame_index)):
        cam = data.cameras[ci]
        np.testing.assert_array_equal(data.image_array(k), scene.load_image(cam, int(frame)))
        np.testing.assert_array_equal(data.valid_array(k), ~scene.load_mask(cam, int(frame)))


def test_sampled_pixels_carry_their_images_colour_direction_and_camera(scene):
    data = load(scene)
    image, row, col = data.pixel_coords(data.valid_pixels)
    for ci, (w, h) in enumerate(SIZES[c] for c in data.cameras):
        m = data.image_sensor[image] == ci
        assert bool(m.any()) and int(row[m].max()) < h and int(col[m].max()) < w
    batch = data.sample_pixels(500, torch.Generator().manual_seed(0))
    # the batch does not return its pixels: find each sample's own by its direction
    for i in range(500):
        k, ci = int(batch["image"][i]), int(batch["sensor"][i])
        assert ci == int(data.image_sensor[k])
        w = SIZES[data.cameras[ci]][0]
        hit = (data.camera_dirs[ci] == batch["dirs"][i]).all(dim=1).nonzero()[:, 0]
        assert len(hit) == 1
        r, c = divmod(int(hit[0]), w)
        assert data.valid_array(k)[r, c]
        expected = torch.as_tensor(data.image_array(k)[r, c]).float() / 255.0
        assert torch.equal(batch["rgb"][i], expected)


def test_blurred_levels_and_the_atlas_blur_each_image_on_its_own(scene):
    from drivepose.nerf.model import occupancy_of
    from drivepose.nerf.photometric import PhotometricProblem, PhotometricSettings
    from drivepose_optimizers.moisst import MoisstOptimizer

    data = load(scene)
    data.set_blur_levels([1.5])
    problem = PhotometricProblem(data, occupancy_of(data, MoisstOptimizer.Config(device="cpu")),
                                 PhotometricSettings(max_points=500), seed=0)
    atlas = problem.atlas(1.5)
    assert atlas.shape == (1, 3, data.canvas_rows, data.W)
    blurred = data.blurred[1.5].view(data.canvas_rows, data.W, 3)
    for k in range(data.n_images):
        h, w = data.camera_size[int(data.image_sensor[k])]
        r0 = int(data.image_row0[k])
        # the image alone, in a canvas-wide strip whose right part is not valid (the normalised blur ignores it)
        img = torch.zeros(1, 3, h, data.W)
        img[0, :, :, :w] = torch.as_tensor(data.image_array(k)).permute(2, 0, 1).float()
        valid = torch.zeros(1, 1, h, data.W)
        valid[0, 0, :, :w] = torch.as_tensor(data.valid_array(k)).float()
        expected = blur_images(img, valid, 1.5)[0]
        assert torch.allclose(atlas[0, :, r0:r0 + h], expected / 255.0, atol=1e-5)
        assert (blurred[r0:r0 + h].permute(2, 0, 1).float() - expected.round()).abs().max() <= 1


def test_the_atlas_reads_each_images_pixels_and_clamps_at_its_border(scene):
    from drivepose.nerf.model import occupancy_of
    from drivepose.nerf.photometric import PhotometricProblem, PhotometricSettings
    from drivepose_optimizers.moisst import MoisstOptimizer

    data = load(scene)
    problem = PhotometricProblem(data, occupancy_of(data, MoisstOptimizer.Config(device="cpu")),
                                 PhotometricSettings(max_points=500), seed=0)
    atlas = problem.atlas(0.0)
    for k in range(data.n_images):
        h, w = data.camera_size[int(data.image_sensor[k])]
        vv, uu = np.mgrid[0:h, 0:w]
        uv = torch.as_tensor(np.stack([uu.ravel(), vv.ravel()], 1), dtype=torch.float32)
        image = torch.full((len(uv),), k)
        got = problem._sample(atlas, uv, image)
        expected = torch.as_tensor(data.image_array(k).reshape(-1, 3)).float() / 255.0
        assert torch.allclose(got, expected, atol=1e-5)
        # past the bottom-right corner: the corner's colour, not the next image's rows or the padding
        beyond = problem._sample(atlas, torch.tensor([[w + 3.0, h + 2.5]]), torch.tensor([k]))
        assert torch.allclose(beyond[0], expected[-1], atol=1e-5)


def test_the_hold_out_split_keeps_its_images_and_masks(scene):
    data = load(scene)
    held = HeldOutImages(data, every=2, offset=1)
    image = data.pixel_coords(data.valid_pixels)[0].numpy()
    assert set(np.unique(image)) == set(held.train.tolist())
    for k in held.held_out:
        ci, frame = int(data.image_sensor[k]), int(data.image_frame_index[k])
        assert held.real(int(k)).shape == (*held.size(int(k)), 3)
        np.testing.assert_array_equal(held.real(int(k)), scene.load_image(data.cameras[ci], frame))
        np.testing.assert_array_equal(held.static_mask(int(k)), ~scene.load_mask(data.cameras[ci], frame))
