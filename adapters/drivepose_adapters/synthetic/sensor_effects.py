"""Sensor effects of real cameras and LiDARs, applied to the rendered data (`Config.realism`).

The renderer's poses stay exact: these effects change only what the sensors record. Every random draw comes from
a per-sensor, per-frame generator the adapter derives from the seed, so the output does not depend on threads.

LiDAR (`lidar_dropouts`)
    The received power of a return is modelled as P = reflectivity * cos(incidence) / range^2 (a Lambertian target
    filling the beam). A return is detected with probability 1 / (1 + (P50 / P)^2): 20 % at half the threshold
    power P50, 80 % at twice it (a soft threshold 6 dB wide). P50 puts the 50 % point of a 10 % target at
    normal incidence at twice the LiDAR's maximum range (the maximum range itself is a hard cut-off);
    road of 10 % reflectivity seen from 1.73 m height then fades out around 46 m for a 120 m sensor, close to the
    HDL-64E S2 datasheet's "50 m for pavement, 120 m for cars and foliage". Dark asphalt far away and surfaces
    seen at grazing incidence lose their returns first; 1 % of the remaining returns miss at random (typical
    for spinning LiDARs in daylight). Range noise stays the Gaussian datasheet sigma of `lidar_range_noise_m`.

Cameras, in the order they act (on the float image, before the clip and the rounding to 8 bits)
    `motion_blur`: the image integrates the scene over the shutter time `exposure_time_ms` (4 ms: daylight,
    typical). Each pixel's centre depth is back-projected at the image time and projected at the ground-truth
    poses of t - e/2 and t + e/2 (static-scene flow: moving objects blur with the static flow); the pixel becomes
    the box filter of that displacement segment centred on it, integrated along the segment's major axis over
    K = 2 round(d / 2) + 1 pixels (d: the major component; at most 17, with a stride beyond 17 px) with linear
    interpolation across. Motion below one pixel leaves the pixel unchanged. At the speeds of the dataset
    presets this is 1-10 px at native size (most on the side cameras). Fisheyes: the flow comes from the same
    back-projection along their unit rays; at the rim of the image circle the filter reads the black outside it.
    `exposure_changes`: auto-exposure and auto white balance. Each camera has its own smooth gain curve over the
    drive, exp of a sum of three low-frequency sinusoids reaching 0.75 or 1.3 (about -0.4 to +0.4 stops), and
    red and blue gains of 1 +- 2 % (a fixed per-camera cast) +- 2 % (a smooth drift), green fixed (typical AWB
    residuals).
    `vignetting`: brightness falls off as cos(theta)^1, theta the ray's angle to the optical axis. Natural
    vignetting is cos^4 theta; lens design and the image processor's lens-shading correction leave an effective
    exponent of about 1 in processed images: about 12 % at the corners of narrow lenses (58 deg diagonal),
    23 % at 80 deg, 36 % at 100 deg (typical). Fisheyes (`mei` cameras, which see past 90 deg) fall off as
    cos(theta / 2)^2 = (1 + cos theta) / 2 instead: 7 % at 30 deg, 50 % at 90 deg, 73 % at 117 deg off axis (the
    rim of image_02's image circle), dark towards the rim as in KITTI-360's fisheye images.
    `sensor_noise`: Poisson-Gaussian noise approximated as Gaussian with variance a * I + b on the value I in
    [0, 1]: a = 1 / 2400 (shot noise of a 2400 electron full scale, typical of small automotive pixels at
    moderate gain) and b = 0.004^2 (read noise, about one 8-bit step): sigma = 1.5 % of full scale in mid-grey.
    Pixels outside a fisheye's image circle (no ray) stay black after all effects.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from drivepose.geometry.camera import CameraModel

from .shading import mm

# --- LiDAR ------------------------------------------------------------------------------------------------------
LIDAR_REFERENCE_REFLECTIVITY = 0.10
LIDAR_REFERENCE_RANGE_FACTOR = 2.0  # 50 % detection of the reference target at normal incidence, x max range
LIDAR_THRESHOLD_EXPONENT = 2.0  # steepness of the soft threshold, in powers of the received power ratio
LIDAR_RANDOM_MISS = 0.01


def lidar_detection_probability(reflectivity: np.ndarray, cos_incidence: np.ndarray, range_m: np.ndarray,
                                max_range_m: float) -> np.ndarray:
    """(N,) probability that each return is detected: soft threshold on reflectivity * cos / range^2, times the
    random-miss rate."""
    p50 = LIDAR_REFERENCE_REFLECTIVITY / (LIDAR_REFERENCE_RANGE_FACTOR * max_range_m) ** 2
    power = np.asarray(reflectivity, np.float64) * np.abs(cos_incidence) / np.maximum(range_m, 1e-3) ** 2
    ratio = p50 / np.maximum(power, 1e-30)
    return (1.0 - LIDAR_RANDOM_MISS) / (1.0 + ratio ** LIDAR_THRESHOLD_EXPONENT)


def lidar_detected(rng: np.random.Generator, reflectivity: np.ndarray, cos_incidence: np.ndarray,
                   range_m: np.ndarray, max_range_m: float) -> np.ndarray:
    """(N,) bool: which returns the sensor records (one uniform draw per return)."""
    p = lidar_detection_probability(reflectivity, cos_incidence, range_m, max_range_m)
    return rng.random(len(p)) < p


# --- cameras: exposure and white balance --------------------------------------------------------------------------
EXPOSURE_GAIN_RANGE = (0.75, 1.3)
WHITE_BALANCE_CAST = 0.02  # fixed per-camera red / blue gain offset, at most
WHITE_BALANCE_DRIFT = 0.02  # smooth red / blue gain drift over the drive, at most
_CURVE_GRID = np.linspace(0.0, 1.0, 257)


def _smooth_unit_curve(rng: np.random.Generator) -> Callable[[np.ndarray], np.ndarray]:
    """A random smooth curve over tau in [0, 1] whose largest magnitude on [0, 1] is 1: three sinusoids of
    0.5 to 4.5 half-periods over the drive."""
    amp = rng.normal(size=3) / np.arange(1, 4)
    freq = rng.uniform(0.5, 1.5, 3) * np.arange(1, 4)
    phase = rng.uniform(0.0, 2 * np.pi, 3)

    def raw(tau):
        return (amp * np.sin(np.pi * freq * np.asarray(tau, np.float64)[..., None] + phase)).sum(-1)

    peak = np.abs(raw(_CURVE_GRID)).max()
    return lambda tau: raw(tau) / peak


class Exposure:
    """Auto-exposure gain and white-balance gains of one camera over the drive [start_ns, end_ns]."""

    def __init__(self, rng: np.random.Generator, start_ns: int, end_ns: int):
        self.start_ns, self.span_ns = int(start_ns), max(int(end_ns) - int(start_ns), 1)
        lo, hi = np.log(EXPOSURE_GAIN_RANGE)
        self._log_mid, self._log_half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        self._gain_curve = _smooth_unit_curve(rng)
        self._cast = rng.uniform(-WHITE_BALANCE_CAST, WHITE_BALANCE_CAST, 2)
        self._wb_curves = (_smooth_unit_curve(rng), _smooth_unit_curve(rng))

    def gains(self, t_ns: int) -> np.ndarray:
        """(3,) float32 RGB gains at time `t_ns`: exposure gain times white balance."""
        tau = np.clip((int(t_ns) - self.start_ns) / self.span_ns, 0.0, 1.0)
        gain = np.exp(self._log_mid + self._log_half * float(self._gain_curve(tau)))
        red, blue = 1.0 + self._cast + WHITE_BALANCE_DRIFT * np.array([float(c(tau)) for c in self._wb_curves])
        return (gain * np.array([red, 1.0, blue])).astype(np.float32)


# --- cameras: vignetting and noise --------------------------------------------------------------------------------
VIGNETTING_EXPONENT = 1.0
NOISE_SHOT = 1.0 / 2400.0  # variance per unit of value (1 / full-scale electrons)
NOISE_READ = 0.004 ** 2  # variance floor


def vignetting(directions_camera: np.ndarray, height: int, width: int, fisheye: bool = False) -> np.ndarray:
    """(H, W, 1) float32 relative illumination of the pixels whose camera-frame ray directions are
    `directions_camera` (H * W, 3), row-major: cos(theta)^n, theta the angle to the optical axis, or for a
    `fisheye` ((1 + cos theta) / 2)^n, which stays positive past 90 deg."""
    d = np.asarray(directions_camera, np.float64)
    cos = d[:, 2] / np.linalg.norm(d, axis=1)
    if fisheye:
        cos = 0.5 * (1.0 + cos)
    return (cos ** VIGNETTING_EXPONENT).astype(np.float32).reshape(height, width, 1)


def add_sensor_noise(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The image plus Gaussian noise of variance NOISE_SHOT * I + NOISE_READ (float32)."""
    sigma = np.sqrt(np.float32(NOISE_SHOT) * np.maximum(image, 0.0) + np.float32(NOISE_READ))
    return image + sigma * rng.standard_normal(image.shape, dtype=np.float32)


# --- cameras: motion blur -----------------------------------------------------------------------------------------
MOTION_BLUR_MAX_HALF = 8  # at most 17 samples per pixel
MOTION_BLUR_MAX_LENGTH_PX = 64.0
MOTION_BLUR_CHUNK_SAMPLES = 1 << 16


def image_displacement(camera: CameraModel, directions_camera: np.ndarray, depth: np.ndarray,
                       T_world_from_camera: np.ndarray, T_start: np.ndarray, T_end: np.ndarray) -> np.ndarray:
    """(H * W, 2) float32 image motion of every pixel's scene point between the poses `T_start` and `T_end`
    (static scene): the point at ray parameter `depth` (inf: sky, a direction) along the pixel's ray (unit-z:
    `depth` is the z-depth; unit length: the distance) at pose `T_world_from_camera`. Zero where the point is
    outside what the camera model maps at one of the two poses (behind a pinhole)."""
    d = np.asarray(directions_camera, np.float32)
    inverse_depth = (1.0 / np.maximum(np.asarray(depth, np.float32), np.float32(1e-6))).ravel()  # sky: 0
    motions = []
    for T in (T_start, T_end):
        # camera-frame point over its depth: R_rel d + t_rel / depth, finite for the sky too
        R_rel = T[:3, :3].T @ T_world_from_camera[:3, :3]
        t_rel = T[:3, :3].T @ (T_world_from_camera[:3, 3] - T[:3, 3])
        motions.append((np.ascontiguousarray(R_rel.T, np.float32), t_rel.astype(np.float32)))
    displacement = np.empty((len(d), 2), np.float32)
    for start in range(0, len(d), MOTION_BLUR_CHUNK_SAMPLES):  # chunks: buffers reused, in cache
        rows = slice(start, start + MOTION_BLUR_CHUNK_SAMPLES)
        uv, ok = [], True
        for R_rel_t, t_rel in motions:
            p = mm(d[rows], R_rel_t)
            p += inverse_depth[rows, None] * t_rel
            pixels, in_front = _project(camera, p)
            uv.append(pixels)
            ok = ok & in_front
        displacement[rows] = np.where(ok[:, None], uv[1] - uv[0], np.float32(0.0))
    return displacement


def _project(camera: CameraModel, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`camera.project` of float32 points, in float32 for undistorted cameras (the flow needs no more)."""
    if camera.is_distorted:
        return camera.project(points)
    K = camera.K.astype(np.float32)
    in_front = points[:, 2] > 1e-6
    inverse_z = 1.0 / np.where(in_front, points[:, 2], np.float32(1.0))
    x, y = points[:, 0] * inverse_z, points[:, 1] * inverse_z
    return np.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 1] * y + K[1, 2]], axis=1), in_front


def _blurred_rows(padded: np.ndarray, padded_width: int, centre: np.ndarray, flow: np.ndarray,
                  stride: np.ndarray, half: int, horizontal: bool) -> np.ndarray:
    """(N, 3) box filters of the segments `flow` centred on the pixels at flat indices `centre` of the padded
    (rows, 3) image, all with mostly horizontal (or all mostly vertical) motion.

    The segment is integrated along its major axis: 2 * half + 1 pixel columns (rows) `stride` apart, each
    weighted by its overlap with the segment and sampled with linear interpolation along the minor axis. The two
    interpolation neighbours make two sparse matrices with the same columns, the second applied to the image
    shifted by one minor step."""
    from scipy.sparse import csr_matrix

    major_step, minor_step = (1, padded_width) if horizontal else (padded_width, 1)
    major, minor = (flow[:, 0], flow[:, 1]) if horizontal else (flow[:, 1], flow[:, 0])
    n, width = len(centre), 2 * half + 1
    offsets = stride.astype(np.float32)[:, None] * np.arange(-half, half + 1, dtype=np.float32)  # major axis
    position = offsets * (minor / major)[:, None]  # along the minor axis, |slope| <= 1
    below = np.floor(position)
    position -= below  # the interpolation weight of the next pixel
    columns = below.astype(np.int32)
    columns *= np.int32(minor_step)
    columns += (offsets.astype(np.int32) * np.int32(major_step) if (stride > 1).any() else
                np.arange(-half, half + 1, dtype=np.int32) * np.int32(major_step))
    columns += centre.astype(np.int32)[:, None]
    # each sample's share: the overlap of its stride-wide cell with the segment [-h, h], over 2 h
    h = 0.5 * np.abs(major)
    share = np.empty((n, width), np.float32)
    share[:] = (stride / (2 * h)).astype(np.float32)[:, None]
    share[:, 0] = share[:, -1] = (h - (half - 0.5) * stride) / (2 * h)
    position *= share
    share -= position
    rows = np.arange(0, n * width + 1, width, dtype=np.int32)
    columns = columns.reshape(-1)
    near = csr_matrix((share.reshape(-1), columns, rows), shape=(n, len(padded)), copy=False)
    far = csr_matrix((position.reshape(-1), columns, rows), shape=(n, len(padded) - minor_step), copy=False)
    return near @ padded + far @ padded[minor_step:]


def motion_blur(image: np.ndarray, displacement: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32: each pixel the box filter of the segment `displacement` (H * W, 2) centred on it.

    Along the segment's major axis the filter takes K = 2 J + 1 pixel columns (rows), J = round(|d| / 2) for
    the major component d; a stride of s > 1 columns keeps J <= MOTION_BLUR_MAX_HALF for long segments. Motion
    below one pixel along the major axis keeps the pixel; segments longer than MOTION_BLUR_MAX_LENGTH_PX are
    shortened to it. Pixels of one J form sparse averaging matrices (C loops over samples and channels)."""
    H, Wd = image.shape[:2]
    image = np.asarray(image, np.float32)
    displacement = np.where(np.isfinite(displacement), displacement, 0.0).astype(np.float32)
    length = np.hypot(displacement[:, 0], displacement[:, 1])
    too_long = length > MOTION_BLUR_MAX_LENGTH_PX  # a point grazing the camera: bound the padding
    if too_long.any():
        displacement[too_long] *= (MOTION_BLUR_MAX_LENGTH_PX / length[too_long])[:, None]
    h = 0.5 * np.abs(displacement).max(axis=1)  # half the major component
    unit_half = np.floor(h + 0.5).astype(np.int64)
    stride = np.where(unit_half <= MOTION_BLUR_MAX_HALF, 1, np.ceil(h / MOTION_BLUR_MAX_HALF)).astype(np.int64)
    half = np.floor(h / stride + 0.5).astype(np.int64)
    out = image.reshape(-1, image.shape[2]).copy()
    if half.max() == 0:
        return out.reshape(image.shape)
    pad = int((half * stride).max()) + 2
    padded_width = Wd + 2 * pad
    padded = np.pad(image, ((pad, pad), (pad, pad), (0, 0)), mode="edge").reshape(-1, image.shape[2])
    horizontal = np.abs(displacement[:, 0]) >= np.abs(displacement[:, 1])
    for j in range(1, int(half.max()) + 1):
        for orientation in (True, False):
            group = np.flatnonzero((half == j) & (horizontal == orientation))
            # in chunks of a few MB: buffers that are reused and stay in cache (fresh large arrays page-fault)
            chunk = max(1, MOTION_BLUR_CHUNK_SAMPLES // (2 * j + 1))
            for start in range(0, len(group), chunk):
                pixels = group[start:start + chunk]
                centre = (pixels // Wd + pad) * padded_width + pixels % Wd + pad
                out[pixels] = _blurred_rows(padded, padded_width, centre, displacement[pixels], stride[pixels], j,
                                            orientation)
    return out.reshape(image.shape)


# --- cameras: all together -----------------------------------------------------------------------------------------
@dataclass
class CameraEffects:
    """The effects switched on for one camera, applied by `apply` in the order of a real camera's pipeline."""

    camera: CameraModel
    directions_camera: np.ndarray  # (H * W, 3) pixel-centre rays (unit z, or unit length for `mei`)
    exposure: Exposure | None = None
    vignette: np.ndarray | None = None  # (H, W, 1)
    noise: bool = False
    motion_blur: bool = False
    no_ray: np.ndarray | None = None  # (H, W) bool: pixels outside a fisheye's image circle, kept black

    @property
    def any(self) -> bool:
        return self.exposure is not None or self.vignette is not None or self.noise or self.motion_blur

    def apply(self, image: np.ndarray, depth: np.ndarray, t_ns: int, T_world_from_camera: np.ndarray,
              T_shutter: tuple[np.ndarray, np.ndarray] | None, rng: np.random.Generator | None) -> np.ndarray:
        """The (H, W, 3) float32 linear image with the effects applied (not clipped): motion blur (poses at
        shutter open and close in `T_shutter`), exposure and white balance, vignetting, noise (`rng`)."""
        if self.motion_blur:
            flow = image_displacement(self.camera, self.directions_camera, depth, T_world_from_camera, *T_shutter)
            image = motion_blur(image, flow)
        if self.exposure is not None:
            image = image * self.exposure.gains(t_ns)
        if self.vignette is not None:
            image = image * self.vignette
        if self.noise:
            image = add_sensor_noise(image, rng)
        if self.no_ray is not None:
            image[self.no_ray] = 0.0
        return image


def quantise(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 of a float image in [0, 1] (clipped, rounded)."""
    return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)


def shutter_times_ns(times_ns: np.ndarray, exposure_time_ms: float, start_ns: int, end_ns: int) -> np.ndarray:
    """(N, 2) shutter open and close times centred on `times_ns`, shifted to lie within [start_ns, end_ns]."""
    half = int(round(exposure_time_ms * 0.5e6))
    centre = np.clip(np.asarray(times_ns, np.int64), start_ns + half, max(end_ns - half, start_ns + half))
    return np.stack([centre - half, centre + half], axis=1)


def camera_effects(realism, camera: CameraModel, directions_camera: np.ndarray, exposure_rng: np.random.Generator,
                   start_ns: int, end_ns: int, has_ray: np.ndarray | None = None) -> CameraEffects:
    """The effects `realism` (a resolved `config.Realism`) switches on for one camera over the drive
    [start_ns, end_ns]; `exposure_rng` draws its exposure and white-balance curves; `has_ray` (H * W,) marks the
    pixels with a ray (None: all)."""
    fisheye = not camera.has_unit_z_rays
    return CameraEffects(
        camera, directions_camera,
        exposure=Exposure(exposure_rng, start_ns, end_ns) if realism.exposure_changes else None,
        vignette=vignetting(directions_camera, camera.height, camera.width, fisheye) if realism.vignetting else None,
        noise=bool(realism.sensor_noise),
        motion_blur=bool(realism.motion_blur) and realism.exposure_time_ms > 0,
        no_ray=None if has_ray is None else ~np.asarray(has_ray, bool).reshape(camera.height, camera.width))


def describe(realism) -> dict:
    """The sensor models `realism` (a resolved `config.Realism`) switches on and their parameters, for the scene
    metadata (None for an effect that is off)."""
    return {
        "lidar_dropouts": {
            "received_power": "reflectivity * cos(incidence) / range^2",
            "detection_probability": "(1 - random_miss) / (1 + (P50 / P)^threshold_exponent)",
            "P50": "reference_reflectivity / (reference_range_factor * max_range_m)^2",
            "reference_reflectivity": LIDAR_REFERENCE_REFLECTIVITY,
            "reference_range_factor": LIDAR_REFERENCE_RANGE_FACTOR,
            "threshold_exponent": LIDAR_THRESHOLD_EXPONENT,
            "random_miss": LIDAR_RANDOM_MISS,
        } if realism.lidar_dropouts else None,
        "motion_blur": {
            "exposure_time_ms": float(realism.exposure_time_ms),
            "flow": "static scene, ground-truth poses at t -+ exposure_time / 2",
            "max_samples": 2 * MOTION_BLUR_MAX_HALF + 1,
            "max_length_px": MOTION_BLUR_MAX_LENGTH_PX,
        } if realism.motion_blur and realism.exposure_time_ms > 0 else None,
        "exposure_changes": {
            "gain_range": list(EXPOSURE_GAIN_RANGE),
            "white_balance_cast": WHITE_BALANCE_CAST,
            "white_balance_drift": WHITE_BALANCE_DRIFT,
        } if realism.exposure_changes else None,
        "vignetting": {"falloff": "cos(off-axis angle)^exponent", "exponent": VIGNETTING_EXPONENT}
        if realism.vignetting else None,
        "sensor_noise": {"variance": "shot * value + read", "shot": NOISE_SHOT, "read": NOISE_READ}
        if realism.sensor_noise else None,
    }
