"""One subsequence's training data, recentred into a local frame for float32 work.

World coordinates stay float64 in numpy; everything handed to torch is expressed in the subsequence's *local*
frame (origin at the mean rig position, x along the direction of travel, z = world z) so the field's box is tight
and float32 keeps sub-millimetre precision. Base poses `T_local_from_rig` are precomputed in float64 at every
image / scan timestamp with drivepose's trajectory model (linear translation + SLERP), then cast to float32.

Dynamic content is excluded: pixels where `scene.load_mask` is True are never sampled, and LiDAR points inside
moving boxes (with a margin covering the initial pose errors) are dropped.

Images are loaded at 1/`downscale` of their stored size (`drivepose.downscale` picks the factor): each image is
cropped to a multiple of the factor (right and bottom) and averaged over factor x factor blocks as it is read,
a block is dynamic where any of its pixels is, and every camera model is the matching
`CameraModel.downscaled`, so ray directions and projections use the downscaled pixels. Factor 1 reads the
images as stored.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from drivepose.downscale import downscale_rgb, downscale_valid
from drivepose.dynamic import points_in_boxes
from drivepose.errors import DriveposeError
from drivepose.geometry import se3
from drivepose.geometry.se3_torch import from_rotvec_translation
from drivepose.model import PoseSet, Subsequence
from drivepose.temporal import deskew, point_time_offsets_s


@dataclass
class LidarFilter:
    min_range_m: float = 1.5  # drops returns from the ego vehicle
    max_range_m: float = 80.0
    dynamic_margin_m: float = 0.5  # moving-box margin; covers initial pose errors of ~20-30 cm
    max_points_per_scan: int | None = None  # random subset per scan (memory); None = all


def local_frame(positions_world: np.ndarray) -> np.ndarray:
    """T_local_from_world: origin at the mean position, x along the principal horizontal direction, z up."""
    centre = positions_world.mean(axis=0)
    xy = positions_world[:, :2] - centre[:2]
    if len(xy) >= 2 and np.linalg.norm(xy[-1] - xy[0]) > 1e-6:
        d = xy[-1] - xy[0]
    else:
        d = np.array([1.0, 0.0])
    yaw = np.arctan2(d[1], d[0])
    c, s = np.cos(yaw), np.sin(yaw)
    R_world_from_local = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return se3.inverse(se3.make(R_world_from_local, centre))


def blur_images(images: torch.Tensor, valid: torch.Tensor, sigma_px: float) -> torch.Tensor:
    """Gaussian blur of (n, C, H, W) float images, leaving out pixels where `valid` (n, 1, H, W) is 0
    (normalised convolution: dynamic objects do not bleed into their static neighbours). Separable, replicate
    padding."""
    import torch.nn.functional as F

    r = max(1, int(math.ceil(3.0 * sigma_px)))
    k = torch.exp(-0.5 * (torch.arange(-r, r + 1, dtype=images.dtype, device=images.device) / sigma_px) ** 2)
    k = k / k.sum()

    def blur(t):
        c = t.shape[1]
        t = F.conv2d(F.pad(t, (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1).expand(c, 1, 1, -1), groups=c)
        return F.conv2d(F.pad(t, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1).expand(c, 1, -1, 1), groups=c)

    return blur(images * valid) / blur(valid).clamp(min=1e-3)


class SubsequenceData:
    """Images, masks, LiDAR rays and base poses of one subsequence, as tensors on `device`; images at
    1/`downscale` of their stored size (module docstring)."""

    def __init__(self, scene, init: PoseSet, subsequence: Subsequence, cameras: list[str], lidars: list[str],
                 device: torch.device, lidar_filter: LidarFilter | None = None, seed: int = 0, downscale: int = 1,
                 within_frame: bool = True, sweep_motion_window_s: float = 0.0):
        """`within_frame` False takes every frame as one instant (rolling shutters and raw sweeps ignored): the
        ablation of `pose.within_frame_time`. `sweep_motion_window_s`: `pose.sweep_motion_window_s`."""
        self.within_frame = within_frame
        self.sweep_motion_window_s = float(sweep_motion_window_s)
        if isinstance(downscale, bool) or int(downscale) != downscale or downscale < 1:
            raise ValueError(f"downscale must be an integer >= 1, got {downscale!r}")
        self.subsequence = subsequence
        self.device = device
        self.downscale = int(downscale)
        self.cameras = list(cameras)
        self.lidars = list(lidars)
        self._set_frame(init, subsequence)
        self._load_cameras(scene, init, subsequence)
        self._load_lidars(scene, init, subsequence, lidar_filter or LidarFilter(), np.random.default_rng(seed))

    def _set_frame(self, init: PoseSet, subsequence: Subsequence) -> None:
        """The knots of the trajectory correction, the time normalisation and the local working frame."""
        traj = init.trajectory
        # Knots of the trajectory correction: the rig samples inside the subsequence (at least the two around it).
        inside = subsequence.contains(traj.timestamps_ns)
        idx = np.nonzero(inside)[0]
        if len(idx) < 2:
            lo = max(0, int(np.searchsorted(traj.timestamps_ns, subsequence.start_ns)) - 1)
            idx = np.arange(lo, min(len(traj), lo + 2))
        self.knot_ns = traj.timestamps_ns[idx]
        self.t0_ns, self.t1_ns = int(min(subsequence.start_ns, self.knot_ns[0])), int(max(subsequence.end_ns,
                                                                                            self.knot_ns[-1]))
        self.T_local_from_world = local_frame(traj.T_world_from_x[idx, :3, 3])
        self.T_world_from_local = se3.inverse(self.T_local_from_world)
        self._set_base_samples(init)

    def _set_base_samples(self, init: PoseSet, margin_ns: int = 500_000_000) -> None:
        """The initial rig trajectory's samples around the subsequence, in the local frame: what `rig_at`
        interpolates at any capture time (a time offset, a rolling-shutter line, a LiDAR point)."""
        t, T_world = init.trajectory.timestamps_ns, init.trajectory.T_world_from_x
        if len(t) == 1:  # one sample: a standing rig
            t, T_world = np.array([t[0], t[0] + 1]), np.concatenate([T_world, T_world])
        lo = max(0, int(np.searchsorted(t, self.t0_ns - margin_ns)) - 1)
        hi = min(len(t), int(np.searchsorted(t, self.t1_ns + margin_ns, side="right")) + 1)
        lo = min(lo, hi - 2)
        T = self.T_local_from_world @ T_world[lo:hi]
        times = (t[lo:hi] - self.t0_ns) * 1e-9
        steps = np.concatenate([np.einsum("nji,nj->ni", T[:-1, :3, :3], T[1:, :3, 3] - T[:-1, :3, 3]),
                                Rotation.from_matrix(np.einsum("nji,njk->nik", T[:-1, :3, :3], T[1:, :3, :3])
                                                     ).as_rotvec()], axis=1)
        dev = self.device
        self.base_time_s = torch.as_tensor(times, dtype=torch.float32, device=dev)
        self.base_T_local_from_rig = torch.as_tensor(T, dtype=torch.float32, device=dev)
        self.base_steps = torch.as_tensor(steps, dtype=torch.float32, device=dev)  # body-frame (dp, rotvec)

    def rig_at(self, time_s: torch.Tensor) -> torch.Tensor:
        """(N, 4, 4) T_local_from_rig of the initial trajectory at `time_s` (N,: seconds from `t0_ns`), linear in
        translation and SLERP in rotation between its samples (drivepose's trajectory model) and differentiable
        in the time; beyond the samples the end segments continue."""
        k = self.base_time_s
        i = torch.clamp(torch.searchsorted(k, time_s.detach().contiguous(), right=True) - 1, 0, len(k) - 2)
        a = ((time_s - k[i]) / (k[i + 1] - k[i]))[:, None]
        step = self.base_steps[i]
        return self.base_T_local_from_rig[i] @ from_rotvec_translation(a * step[:, 3:], a * step[:, :3])

    def _load_cameras(self, scene, init: PoseSet, subsequence: Subsequence) -> None:
        """Every camera image inside the subsequence (stacked in one canvas), its valid pixels and base pose."""
        device = self.device
        images, masks_valid, sensor_of, ts_img, frame_of = [], [], [], [], []
        self.camera_dirs: list[torch.Tensor] = []  # per camera sensor: (H*W, 3) unit directions, camera frame
        self.camera_size: list[tuple[int, int]] = []
        f = self.downscale
        # intrinsics of the loaded (downscaled) pixels: projections and ray directions
        self.camera_models = [scene.sensors[cam].camera.downscaled(f) for cam in self.cameras]
        for ci, cam in enumerate(self.cameras):
            model = self.camera_models[ci]
            dirs = model.unproject(model.pixel_centers())
            has_ray = np.isfinite(dirs).all(axis=1).reshape(model.height, model.width)  # `mei`: the image circle
            dirs = np.where(has_ray.reshape(-1, 1), dirs, [0.0, 0.0, 1.0])
            dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
            self.camera_dirs.append(torch.as_tensor(dirs, dtype=torch.float32, device=device))
            self.camera_size.append((model.height, model.width))
            frames = scene.frames(cam)
            sel = np.nonzero(subsequence.contains(frames.timestamps_ns))[0]
            for i in sel:
                rgb = scene.load_image(cam, int(i))
                mask = scene.load_mask(cam, int(i))
                valid = np.ones(rgb.shape[:2], bool) if mask is None else ~mask
                if f > 1:  # as each image is read: only the downscaled copy is kept
                    rgb, valid = downscale_rgb(rgb, f), downscale_valid(valid, f)
                valid = valid & has_ray[: valid.shape[0], : valid.shape[1]]  # no ray, no colour to fit
                images.append(torch.from_numpy(np.array(rgb)))
                masks_valid.append(valid)
                sensor_of.append(ci)
                ts_img.append(int(frames.timestamps_ns[i]))
                frame_of.append(int(i))
        # One canvas as wide as the widest camera, the images stacked down it, each in its camera's rows: image k
        # holds rows image_row0[k] .. image_row0[k + 1]. A narrower camera wastes only the columns right of it
        # (padding every image to the largest height and width wasted a third of the image memory on KITTI-360's
        # 188-row perspective cameras beside its 700-row fisheyes).
        heights = [self.camera_size[c][0] for c in sensor_of]
        self.H = max((h for h, _ in self.camera_size), default=1)  # the tallest camera (padded render arrays)
        self.W = W = max((w for _, w in self.camera_size), default=1)
        self.image_row0 = np.concatenate([[0], np.cumsum(heights, dtype=np.int64)]).astype(np.int64)
        self.canvas_rows = rows = int(self.image_row0[-1])
        self._row0 = torch.as_tensor(self.image_row0, device=device)
        self.n_images = len(images)
        img = torch.zeros(rows, W, 3, dtype=torch.uint8)
        valid = np.zeros((rows, W), bool)
        for k, (im, mv) in enumerate(zip(images, masks_valid)):
            ch, cw = self.camera_size[sensor_of[k]]
            h, w = min(ch, im.shape[0]), min(cw, im.shape[1])
            r0 = int(self.image_row0[k])
            img[r0:r0 + h, :w] = im[:h, :w]
            valid[r0:r0 + h, :w] = mv[:h, :w]
        self.images = img.reshape(rows * W, 3).to(device)
        self._valid_canvas = valid  # (canvas_rows, W) for the blurred targets (set_blur_levels)
        self.blurred: dict[float, torch.Tensor] = {}  # sigma px -> images blurred like self.images (uint8)
        self.valid_pixels = torch.as_tensor(np.nonzero(valid.reshape(-1))[0], dtype=torch.int64, device=device)
        self.image_sensor = torch.as_tensor(np.asarray(sensor_of, dtype=np.int64), device=device)
        self.image_timestamps_ns = np.asarray(ts_img, dtype=np.int64)
        # Rolling shutters (drivepose/temporal.py): per camera the readout (s), whether lines are rows, whether
        # they run backwards, and the stored size (line times are of the stored image, whatever the downscale).
        self.camera_readout = []
        for cam in self.cameras:
            sensor = scene.sensors[cam]
            direction = sensor.readout_direction
            rows = direction in ("top_to_bottom", "bottom_to_top")
            backwards = direction in ("bottom_to_top", "right_to_left")
            self.camera_readout.append((float(sensor.readout_ns) * 1e-9, rows, backwards, int(sensor.height),
                                        int(sensor.width)))
        self.rolling_shutter = self.within_frame and any(r[0] > 0 for r in self.camera_readout)
        self.image_frame_index = np.asarray(frame_of, dtype=np.int64)
        # The rig at each image's capture time under `init`'s time offsets, that time (s from t0) and its tau (where
        # T_cor is taken), from which a dt correction or a rolling-shutter line moves it (drivepose/nerf/pose.py).
        shift_ns = np.asarray([init.time_offset_ns(self.cameras[c]) for c in sensor_of], dtype=np.int64)
        self.image_tau = torch.as_tensor(self.tau(self.image_timestamps_ns + shift_ns), dtype=torch.float32,
                                         device=device)
        self.image_T_local_from_rig = self._base_poses(init, self.image_timestamps_ns, shift_ns)
        self.image_time_s = self._time_s(self.image_timestamps_ns + shift_ns)
        self.T_rig_from_camera = torch.as_tensor(
            np.stack([init.T_rig_from_sensor(c) for c in self.cameras]) if self.cameras else np.zeros((0, 4, 4)),
            dtype=torch.float32, device=device)

    def _load_lidars(self, scene, init: PoseSet, subsequence: Subsequence, lf: LidarFilter,
                     rng: np.random.Generator) -> None:
        """Every LiDAR scan inside the subsequence: rays (minus moving objects) and the points in the local frame."""
        device = self.device
        boxes = scene.boxes()
        moving = boxes.select(boxes.moving) if len(boxes) else boxes
        dirs_all, ranges_all, scan_all, occ_points, times_all = [], [], [], [], []
        scan_ts, scan_sensor = [], []
        for li, lidar in enumerate(self.lidars):
            frames = scene.frames(lidar)
            sel = np.nonzero(subsequence.contains(frames.timestamps_ns))[0]
            for i in sel:
                t = int(frames.timestamps_ns[i])
                raw = scene.load_points(lidar, int(i))
                pts = raw[:, :3].astype(np.float64)
                # A sweep that is not motion-compensated keeps its rays as measured, each with its time (the field
                # stages place each ray with the current trajectory at that time); the fixed points of the
                # occupancy grid and stage 0 are deskewed on the initial trajectory.
                times = point_time_offsets_s(scene.sensors[lidar], raw) if self.within_frame else None
                placed = deskew(pts, times, init, lidar, t, motion_window_s=self.sweep_motion_window_s)
                if times is None:
                    times = np.zeros(len(pts))
                r = np.linalg.norm(pts, axis=1)
                keep = (r >= lf.min_range_m) & (r <= lf.max_range_m)
                T_world_from_lidar = init.T_world_from_sensor(lidar, t, outside="clamp")[0]
                if len(moving):
                    near = moving.at_time(t, tolerance_ns=0)
                    if len(near) == 0:  # boxes sampled at other times: use the closest sample per object
                        near = _closest_boxes(moving, t)
                    if len(near):
                        keep &= ~points_in_boxes(se3.transform_points(T_world_from_lidar, placed), near,
                                                 lf.dynamic_margin_m)
                pts, r, placed, times = pts[keep], r[keep], placed[keep], times[keep]
                if lf.max_points_per_scan and len(pts) > lf.max_points_per_scan:
                    pick = rng.choice(len(pts), lf.max_points_per_scan, replace=False)
                    pts, r, placed, times = pts[pick], r[pick], placed[pick], times[pick]
                k = len(scan_ts)
                dirs_all.append(pts / r[:, None])
                ranges_all.append(r)
                times_all.append(times)
                scan_all.append(np.full(len(r), k, np.int64))
                occ_points.append(se3.transform_points(self.T_local_from_world @ T_world_from_lidar, placed))
                scan_ts.append(t)
                scan_sensor.append(li)
        if not scan_ts:
            raise DriveposeError("no LiDAR scan inside the subsequence", f"subsequence {subsequence.id}",
                                 "the neural-field optimizers need the reference LiDAR: check the subsequence bounds")
        self.lidar_dirs = torch.as_tensor(np.concatenate(dirs_all), dtype=torch.float32, device=device)
        self.lidar_ranges = torch.as_tensor(np.concatenate(ranges_all), dtype=torch.float32, device=device)
        self.lidar_scan = torch.as_tensor(np.concatenate(scan_all), device=device)
        ray_times = np.concatenate(times_all)
        # None where every ray shares its scan's instant (compensated sweeps): the per-scan poses of before
        self.lidar_time_s = torch.as_tensor(ray_times, dtype=torch.float32, device=device) if ray_times.any() \
            else None
        self.scan_timestamps_ns = np.asarray(scan_ts, dtype=np.int64)
        self.scan_sensor = torch.as_tensor(np.asarray(scan_sensor, dtype=np.int64), device=device)
        scan_shift_ns = np.asarray([init.time_offset_ns(self.lidars[li]) for li in scan_sensor], dtype=np.int64)
        self.scan_tau = torch.as_tensor(self.tau(self.scan_timestamps_ns + scan_shift_ns), dtype=torch.float32,
                                        device=device)
        self.scan_T_local_from_rig = self._base_poses(init, self.scan_timestamps_ns, scan_shift_ns)
        self.scan_time_s = self._time_s(self.scan_timestamps_ns + scan_shift_ns)
        # how far each sweep's rays are from its stamp (s): the span `nerf.pose.point_motion` interpolates over
        self.scan_half_span_s = torch.as_tensor([float(np.abs(t).max()) if len(t) else 0.0 for t in times_all],
                                                dtype=torch.float32, device=device)
        self.T_rig_from_lidar = torch.as_tensor(np.stack([init.T_rig_from_sensor(s) for s in self.lidars]),
                                                dtype=torch.float32, device=device)
        self.points_local = np.concatenate(occ_points)  # for the occupancy grid and the field's box

    # --- time and poses -------------------------------------------------------------------------------------
    def _time_s(self, capture_ns: np.ndarray) -> torch.Tensor:
        """Capture times (int64 ns) as float32 seconds from `t0_ns`, the time axis of `rig_at`."""
        return torch.as_tensor((np.asarray(capture_ns, np.int64) - self.t0_ns) * 1e-9, dtype=torch.float32,
                               device=self.device)

    def tau_of_time_s(self, time_s: torch.Tensor) -> torch.Tensor:
        """`tau` of times in seconds from `t0_ns` (torch, differentiable)."""
        return 2.0 * time_s / (max(self.t1_ns - self.t0_ns, 1) * 1e-9) - 1.0

    @property
    def tau_per_s(self) -> float:
        """How much tau grows per second."""
        return 2.0 / (max(self.t1_ns - self.t0_ns, 1) * 1e-9)

    def tau(self, timestamps_ns: np.ndarray) -> np.ndarray:
        """Times normalised to [-1, 1] over the subsequence (float64 arithmetic on int64 ns differences)."""
        span = max(self.t1_ns - self.t0_ns, 1)
        return 2.0 * (np.asarray(timestamps_ns, dtype=np.int64) - self.t0_ns).astype(np.float64) / span - 1.0

    @property
    def knot_tau(self) -> np.ndarray:
        return self.tau(self.knot_ns)

    def _base_poses(self, init: PoseSet, timestamps_ns: np.ndarray, shift_ns: np.ndarray) -> torch.Tensor:
        """T_local_from_rig at each frame's capture time: its stamp (clamped to the trajectory) plus its sensor's
        time offset (continued past the trajectory's ends, as `PoseSet.T_world_from_sensor` does)."""
        if not len(timestamps_ns):
            return torch.zeros((0, 4, 4), dtype=torch.float32, device=self.device)
        traj = init.trajectory
        t = np.clip(timestamps_ns, traj.start_ns, traj.end_ns)
        T_world_from_rig = traj.at(t, "clamp") if not shift_ns.any() else traj.at(t + shift_ns, "extrapolate")
        return torch.as_tensor(self.T_local_from_world @ T_world_from_rig, dtype=torch.float32, device=self.device)

    def bounding_box(self, margin_m: float = 1.0, max_distance_m: float = 60.0) -> tuple[np.ndarray, np.ndarray]:
        """Local box around the LiDAR points within `max_distance_m` (horizontally) of the trajectory."""
        rig = self.scan_T_local_from_rig[:, :3, 3].cpu().numpy().astype(np.float64)
        p = self.points_local
        # horizontal distance to the nearest of ~16 trajectory samples, one sample at a time on blocks of points
        # that stay in the CPU cache: the (points x samples) array at once took 7 s and 400 MB per default-preset
        # subsequence, and whole-array passes slow down more than linearly once a drive's points outgrow the cache
        d = np.full(len(p), np.inf)
        samples = rig[::max(1, len(rig) // 16), :2]
        for a in range(0, len(p), 1 << 16):
            block, nearest = p[a:a + (1 << 16)], d[a:a + (1 << 16)]
            for x, y in samples:
                np.minimum(nearest, np.sqrt((block[:, 0] - x) ** 2 + (block[:, 1] - y) ** 2), out=nearest)
        p = p[d <= max_distance_m]
        lo = np.minimum(p.min(axis=0), rig.min(axis=0)) - margin_m
        hi = np.maximum(p.max(axis=0), rig.max(axis=0)) + margin_m
        return lo, hi

    # --- blurred targets (image-space coarse-to-fine) ----------------------------------------------------------
    def set_blur_levels(self, sigmas_px) -> None:
        """Precompute Gaussian-blurred copies of every image (sigma in pixels, > 0).

        Early in a stage the photometric loss compares rendered rays with blurred images: the field can fit a
        blurred scene well long before it can fit the sharp one, so the pose gradient is not dominated by what the
        field cannot represent yet, and the basin of the pose is as wide as the blur. Dynamic pixels are left out
        of the blur (normalised convolution) so moving objects do not bleed into their static neighbours.
        """
        for sigma in sorted({float(x) for x in sigmas_px if float(x) > 0}):
            if sigma in self.blurred:
                continue
            out = torch.empty(self.canvas_rows, self.W, 3, dtype=torch.uint8)
            for r0, r1, img, valid in self.image_chunks():  # bounded memory on long subsequences
                blurred = blur_images(img, valid, sigma).clamp(0, 255).round().to(torch.uint8)
                out[r0:r1] = blurred.permute(0, 2, 3, 1).reshape(r1 - r0, self.W, 3)
            self.blurred[sigma] = out.reshape(-1, 3).to(self.device)

    def image_chunks(self, max_images: int = 16):
        """(first canvas row, end row, images (n, 3, h, W) float 0-255 on the CPU, valid (n, 1, h, W)) for runs of
        at most `max_images` consecutive images of one camera height, covering the canvas in order: what a
        convolution over whole images (the blurred levels) takes, a chunk at a time."""
        n, W = self.n_images, self.W
        canvas = self.images.view(self.canvas_rows, W, 3)
        a = 0
        while a < n:
            h = int(self.image_row0[a + 1] - self.image_row0[a])
            b = a + 1
            while b < min(n, a + max_images) and int(self.image_row0[b + 1] - self.image_row0[b]) == h:
                b += 1
            r0, r1 = int(self.image_row0[a]), int(self.image_row0[b])
            img = canvas[r0:r1].view(b - a, h, W, 3).permute(0, 3, 1, 2).float().cpu()
            valid = torch.from_numpy(self._valid_canvas[r0:r1].reshape(b - a, 1, h, W)).float()
            yield r0, r1, img, valid
            a = b

    def pixel_coords(self, flat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(image, row, column) of flat canvas pixel indices (those of `images`, `valid_pixels`)."""
        canvas_row = flat // self.W
        image = torch.searchsorted(self._row0, canvas_row, right=True) - 1
        return image, canvas_row - self._row0[image], flat % self.W

    def _image_window(self, k: int) -> tuple[slice, slice]:
        """(rows, columns) of image k in the canvas."""
        h, w = self.camera_size[int(self.image_sensor[k])]
        r0 = int(self.image_row0[k])
        return slice(r0, r0 + h), slice(0, w)

    def image_array(self, k: int) -> np.ndarray:
        """(h, w, 3) uint8 image k as loaded (downscaled)."""
        return self.images.view(self.canvas_rows, self.W, 3)[self._image_window(k)].cpu().numpy()

    def valid_array(self, k: int) -> np.ndarray:
        """(h, w) bool: the pixels of image k that are sampled (not dynamic, with a ray)."""
        return self._valid_canvas[self._image_window(k)].copy()

    def _target_rgb(self, flat: torch.Tensor, blur_px: float) -> torch.Tensor:
        """Colours at flat pixel indices, blurred by `blur_px` (linear blend of the two nearest precomputed levels)."""
        sharp = self.images[flat].float() / 255.0
        if blur_px <= 0 or not self.blurred:
            return sharp
        levels = [0.0, *sorted(self.blurred)]
        blur_px = min(blur_px, levels[-1])
        hi = next(i for i, s in enumerate(levels) if s >= blur_px)
        if levels[hi] == blur_px:
            return sharp if hi == 0 else self.blurred[levels[hi]][flat].float() / 255.0
        lo = hi - 1
        a = sharp if lo == 0 else self.blurred[levels[lo]][flat].float() / 255.0
        b = self.blurred[levels[hi]][flat].float() / 255.0
        f = (blur_px - levels[lo]) / (levels[hi] - levels[lo])
        return a * (1 - f) + b * f

    # --- batches --------------------------------------------------------------------------------------------
    def sample_pixels(self, n: int, generator: torch.Generator, blur_px: float = 0.0) -> dict[str, torch.Tensor]:
        """n random non-dynamic pixels: image index, camera sensor index, unit direction (camera frame), RGB
        (blurred by `blur_px` pixels when `set_blur_levels` prepared such levels)."""
        pick = torch.randint(len(self.valid_pixels), (n,), generator=generator, device=self.device)
        flat = self.valid_pixels[pick]
        image, row, col = self.pixel_coords(flat)
        sensor = self.image_sensor[image]
        dirs = torch.empty(n, 3, device=self.device)
        for ci, cd in enumerate(self.camera_dirs):
            m = sensor == ci
            if bool(m.any()):
                dirs[m] = cd[row[m] * self.camera_size[ci][1] + col[m]]
        rgb = self._target_rgb(flat, blur_px)
        batch = {"image": image, "sensor": sensor, "dirs": dirs, "rgb": rgb}
        if self.rolling_shutter:
            batch["line_s"] = self.line_times_s(sensor, col.float(), row.float())
        return batch

    def half_readout_s(self, sensor: torch.Tensor) -> torch.Tensor:
        """(N,) half the readout (s) of cameras `sensor`: a line's time runs +- this around its image's."""
        return torch.tensor([r[0] / 2 for r in self.camera_readout], device=self.device)[sensor]

    def line_times_s(self, sensor: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """(N,) capture time (s) of loaded pixels (u, v) of cameras `sensor` relative to their image's stamp (and
        time offset): `temporal.line_time_offsets_s` on the stored image's line (pixel centres at integers)."""
        out = torch.zeros(len(sensor), device=self.device)
        f = float(self.downscale)
        for ci, (readout_s, rows, backwards, height, width) in enumerate(self.camera_readout):
            m = sensor == ci
            if readout_s == 0 or not bool(m.any()):
                continue
            line = (v[m] if rows else u[m]) * f + (f - 1) / 2  # the stored pixel at the block's centre
            fraction = (line + 0.5) / (height if rows else width)
            out[m] = ((1.0 - fraction if backwards else fraction) - 0.5) * readout_s
        return out

    def sample_lidar(self, n: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
        pick = torch.randint(len(self.lidar_ranges), (n,), generator=generator, device=self.device)
        batch = {"scan": self.lidar_scan[pick], "dirs": self.lidar_dirs[pick], "ranges": self.lidar_ranges[pick]}
        if self.lidar_time_s is not None:
            batch["time_s"] = self.lidar_time_s[pick]
        return batch


def _closest_boxes(boxes, t: int):
    """Per object, the box sampled closest in time to t (within 0.2 s)."""
    keep = np.zeros(len(boxes), bool)
    for obj in np.unique(boxes.instance_ids):
        m = np.nonzero(boxes.instance_ids == obj)[0]
        j = m[np.argmin(np.abs(boxes.timestamps_ns[m] - t))]
        if abs(int(boxes.timestamps_ns[j]) - t) <= 200_000_000:
            keep[j] = True
    return boxes.select(keep)
