"""Hold camera frames out of a neural field's training and render them back as full images.

The novel-view-synthesis protocol (Herau et al., "NeRF-LiDAR") trains on one camera frame out of two and scores
the others. `HeldOutImages` splits a `SubsequenceData`'s images per camera by time order, then restricts the
pixels the training loop samples (`data.valid_pixels`) to the training images, keeping what the scores need:
the held-out images, their dynamic masks (True = static pixel that counts) and their camera sizes.
`render_image` renders one image of the subsequence completely, in chunks, under `torch.no_grad()`.

```python
data = SubsequenceData(scene, poses, subsequence, cameras, lidars, device)
held = HeldOutImages(data, every=2, offset=1)     # before building the model / training
...train on data...
rgb = render_image(model, T_local_from_camera, held.held_out[0], chunk=8192, generator=gen)
```
"""
from __future__ import annotations

import numpy as np
import torch

from .data import SubsequenceData


def split_per_camera(image_sensor: np.ndarray, image_timestamps_ns: np.ndarray, every: int = 2,
                     offset: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(train, held_out) image indices: per camera, the images in time order, position j held out when
    `j % every == offset`. Per camera the split is independent, so every camera keeps training frames."""
    if every < 2 or not 0 <= offset < every:
        raise ValueError(f"hold-out every={every}, offset={offset}: need every >= 2 and 0 <= offset < every")
    image_sensor = np.asarray(image_sensor)
    held = np.zeros(len(image_sensor), bool)
    for ci in np.unique(image_sensor):
        idx = np.flatnonzero(image_sensor == ci)
        idx = idx[np.argsort(np.asarray(image_timestamps_ns)[idx], kind="stable")]
        held[idx[np.arange(len(idx)) % every == offset]] = True
    return np.flatnonzero(~held), np.flatnonzero(held)


class HeldOutImages:
    """The hold-out split of a `SubsequenceData`; constructing it restricts `data.valid_pixels` to training images.

    Indices (`train`, `held_out`) are image indices of `data` (the order of `data.image_sensor`).
    """

    def __init__(self, data: SubsequenceData, every: int = 2, offset: int = 1):
        self.data = data
        self.every, self.offset = every, offset
        sensor = data.image_sensor.cpu().numpy()
        self.train, self.held_out = split_per_camera(sensor, data.image_timestamps_ns, every, offset)
        valid = data.valid_pixels
        is_train = torch.zeros(data.n_images, dtype=torch.bool, device=valid.device)
        is_train[torch.as_tensor(self.train, device=valid.device)] = True
        data.valid_pixels = valid[is_train[data.pixel_coords(valid)[0]]]

    def size(self, k: int) -> tuple[int, int]:
        """(height, width) of image k (its camera's size)."""
        return self.data.camera_size[int(self.data.image_sensor[k])]

    def camera(self, k: int) -> str:
        return self.data.cameras[int(self.data.image_sensor[k])]

    def real(self, k: int) -> np.ndarray:
        """(h, w, 3) uint8 image k as loaded."""
        return self.data.image_array(k)

    def static_mask(self, k: int) -> np.ndarray:
        """(h, w) bool: True where image k's pixel is not on a dynamic object (the pixels that are scored)."""
        return self.data.valid_array(k)  # the canvas keeps every image's mask; training forgets the held-out

    def per_camera(self, indices: np.ndarray) -> dict[str, int]:
        out = {c: 0 for c in self.data.cameras}
        for k in indices:
            out[self.camera(int(k))] += 1
        return out


@torch.no_grad()
def render_image(model, T_local_from_camera: torch.Tensor, k: int, chunk: int = 8192,
                 generator: torch.Generator | None = None) -> np.ndarray:
    """(h, w, 3) float32 colours in [0, 1] of every pixel of image k of `model.data`, with the camera pose
    `T_local_from_camera[k]` (from `model.camera_poses`; a rolling-shutter camera's lines moved to their times),
    rendered `chunk` rays at a time."""
    from .pose import line_motion

    d = model.data
    ci = int(d.image_sensor[k])
    h, w = d.camera_size[ci]
    dirs = d.camera_dirs[ci]
    sensor = torch.full((chunk,), ci, dtype=torch.int64, device=d.device)
    T = T_local_from_camera[k]
    rolling = d.rolling_shutter and d.camera_readout[ci][0] > 0
    out = []
    for start in range(0, len(dirs), chunk):
        dc = dirs[start:start + chunk]
        n = len(dc)
        T_rays = T.expand(n, 4, 4)
        if rolling:
            pixel = torch.arange(start, start + n, device=d.device)
            line_s = d.line_times_s(sensor[:n], (pixel % w).float(), (pixel // w).float())
            image = torch.full((n,), k, device=d.device)
            T_rays = line_motion(d, model.trajectory, d.image_time_s, image).at(line_s) @ T_rays
        rgb = model.render_camera(dc, sensor[:n], T_rays, generator)["rgb"]
        out.append(rgb.float().cpu())
    return torch.cat(out).clamp(0.0, 1.0).view(h, w, 3).numpy()


__all__ = ["split_per_camera", "HeldOutImages", "render_image"]
