"""Camera models (OpenCV axes: x right, y down, z forward).

Pixel convention is OpenCV's, as the datasets' intrinsics are: the centre of pixel (col, row) is at (u, v) =
(col, row). COLMAP puts it at (col + 0.5, row + 0.5): add 0.5 to cx, cy when handing K to COLMAP.

`pinhole` and `opencv` (radial-tangential k1, k2, p1, p2, k3, the model of OpenCV, COLMAP `FULL_OPENCV` with
k4..k6 = 0 and Waymo) are implemented here in numpy; undistortion is a vectorised damped Newton iteration
(OpenCV's fixed-point `undistortPoints` scheme diverges at the corners of strong lenses). OpenCV itself is not a
dependency of drivepose, hence the few lines here.

`mei` is the unified omnidirectional model of Mei & Rives (ICRA 2007) that KITTI-360's fisheyes are calibrated in
(`image_02.yaml`: `xi`, `k1 k2 p1 p2`, `gamma1 gamma2 u0 v0`): a point X goes to the unit sphere, x_s = X / |X|,
is projected from (0, 0, -xi) onto the plane, m = (x_s, y_s) / (z_s + xi), then through the same
radial-tangential distortion (k3 = 0) and K = [[gamma1, 0, u0], [0, gamma2, v0], [0, 0, 1]]. Its field of view
passes 180°. `distortion` holds `xi`, `k1`, `k2`, `p1`, `p2`. The inverse of the sphere-to-plane step is closed form:
x_s = f m + (0, 0, -xi) with f = (xi + sqrt(1 + (1 - xi²) |m|²)) / (1 + |m|²). OpenCV has the model only in
opencv-contrib (`cv2.omnidir`) and COLMAP / pycolmap has no MEI model at all, hence the implementation here.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import DriveposeError

OPENCV_KEYS = ("k1", "k2", "p1", "p2", "k3")
MEI_KEYS = ("xi", "k1", "k2", "p1", "p2")
CAMERA_MODELS = ("pinhole", "opencv", "mei")


@dataclass(frozen=True)
class CameraModel:
    width: int
    height: int
    K: np.ndarray
    model: str = "pinhole"
    distortion: dict[str, float] | None = field(default=None)

    def __post_init__(self):
        if self.model not in CAMERA_MODELS:
            raise DriveposeError(f"unknown camera model {self.model!r}", "camera", f"use one of {CAMERA_MODELS}")
        if self.model in ("opencv", "mei"):
            keys = OPENCV_KEYS if self.model == "opencv" else MEI_KEYS
            extra = set(self.distortion or {}) - set(keys)
            if extra:
                raise DriveposeError(f"unknown distortion keys {sorted(extra)} for model {self.model}",
                                     "camera.distortion", f"use {keys}")
        if self.model == "mei":
            xi = (self.distortion or {}).get("xi")
            if xi is None or not np.isfinite(float(xi)) or float(xi) < 0:
                raise DriveposeError(f"model mei needs a finite mirror parameter xi >= 0, got {xi!r}",
                                     "camera.distortion", "give the calibration's mirror_parameters xi")

    @property
    def coeffs(self) -> tuple[float, float, float, float, float]:
        """Radial-tangential (k1, k2, p1, p2, k3) of `distort` (k3 = 0 for `mei`)."""
        d = self.distortion or {}
        return tuple(float(d.get(k, 0.0)) for k in OPENCV_KEYS)  # type: ignore[return-value]

    @property
    def xi(self) -> float:
        """The mirror parameter of `mei` (0 for the other models, for which the sphere step is the identity)."""
        return float((self.distortion or {}).get("xi", 0.0)) if self.model == "mei" else 0.0

    @property
    def is_distorted(self) -> bool:
        """True when pixels are not K @ (x/z, y/z, 1): lens distortion, or any `mei` camera."""
        return self.model == "mei" or (self.model == "opencv" and any(c != 0.0 for c in self.coeffs))

    @property
    def has_unit_z_rays(self) -> bool:
        """Whether `unproject` gives (x, y, 1) rays; `mei` gives unit-length rays, as some see behind z = 0."""
        return self.model != "mei"

    @property
    def sphere_limit(self) -> float:
        """`mei` projects the unit-sphere points with z_s > -limit one to one (limit = xi, or 1 / xi for xi > 1:
        beyond it the image folds back onto itself). -1 (no limit) at xi = 1, 0 for a pinhole."""
        xi = self.xi
        return xi if xi <= 1.0 else 1.0 / xi

    def distort(self, xy: np.ndarray) -> np.ndarray:
        """Normalised undistorted image coordinates (N, 2) -> distorted."""
        if not any(self.coeffs):
            return xy
        k1, k2, p1, p2, k3 = self.coeffs
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def _distort_with_jacobian(self, x: np.ndarray, y: np.ndarray):
        k1, k2, p1, p2, k3 = self.coeffs
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dradial = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        j_xx = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
        j_yy = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
        j_xy = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y  # d xd / d y = d yd / d x
        return xd, yd, j_xx, j_xy, j_yy

    def undistort(self, xy_distorted: np.ndarray, iterations: int = 20) -> np.ndarray:
        """Inverse of `distort`: damped Newton iterations (at most `iterations`) started at the distorted point.

        OpenCV's fixed-point iteration (`undistortPoints`) diverges at the image corners of strongly distorted
        lenses such as KITTI-360's perspective cameras (k1 = -0.34); Newton converges there in a few steps.
        """
        if not any(self.coeffs):
            return xy_distorted
        xy_distorted = np.asarray(xy_distorted, dtype=np.float64)
        shape = xy_distorted.shape
        xd, yd = xy_distorted.reshape(-1, 2).T
        x, y = xd.copy(), yd.copy()
        gx, gy, a, b, d = self._distort_with_jacobian(x, y)
        e0 = np.hypot(gx - xd, gy - yd)
        todo = np.flatnonzero(e0 > 1e-14)  # normalised units: 1e-14 is ~1e-11 px
        gx, gy, a, b, d, e0 = gx[todo], gy[todo], a[todo], b[todo], d[todo], e0[todo]
        for _ in range(max(int(iterations), 1)):
            if len(todo) == 0:
                break
            px, py, tx, ty = x[todo], y[todo], xd[todo], yd[todo]
            rx, ry = gx - tx, gy - ty
            det = a * d - b * b
            det = np.where(np.abs(det) > 1e-12, det, 1e-12)
            sx, sy = (d * rx - b * ry) / det, (a * ry - b * rx) / det
            step = np.ones(len(todo))
            for _ in range(8):  # halve the step where it does not reduce the residual
                nx, ny = px - step * sx, py - step * sy
                hx, hy, ha, hb, hd = self._distort_with_jacobian(nx, ny)
                e1 = np.hypot(hx - tx, hy - ty)
                worse = e1 >= e0
                if not worse.any():
                    break
                step = np.where(worse, step * 0.5, step)
            better = e1 < e0
            x[todo] = np.where(better, nx, px)
            y[todo] = np.where(better, ny, py)
            # keep iterating points that improved and are not yet converged; the others have stalled
            keep = better & (e1 > 1e-14)
            todo = todo[keep]
            gx, gy, a, b, d, e0 = hx[keep], hy[keep], ha[keep], hb[keep], hd[keep], e1[keep]
        return np.stack([x, y], axis=-1).reshape(shape)

    def project(self, points_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) of camera-frame points (N, 3) and a mask of the points the model maps: in front of the
        camera (z > 0), or for `mei` on the one-to-one part of the sphere (z_s > -`sphere_limit`). Whether a pixel
        is inside the image is `in_image`'s question."""
        p = np.asarray(points_camera, dtype=np.float64)
        if self.model == "mei":
            norm = np.linalg.norm(p, axis=-1)
            z_s = p[..., 2] / np.where(norm > 0, norm, 1.0)
            valid = (norm > 1e-12) & (z_s > -self.sphere_limit + 1e-12)
            denom = np.where(valid, norm * (z_s + self.xi), 1.0)  # |X| (z_s + xi) = z + xi |X|
            xy = p[..., :2] / denom[..., None]
        else:
            z = p[..., 2]
            valid = z > 1e-9
            xy = p[..., :2] / np.where(valid, z, 1.0)[..., None]
        xy = self.distort(xy)
        K = self.K
        uv = np.stack([K[0, 0] * xy[..., 0] + K[0, 1] * xy[..., 1] + K[0, 2], K[1, 1] * xy[..., 1] + K[1, 2]], axis=-1)
        return uv, valid

    def unproject(self, uv: np.ndarray) -> np.ndarray:
        """Ray directions (N, 3) in the camera frame for pixel coordinates (N, 2): unit-z (x, y, 1) for `pinhole`
        and `opencv`; unit length for `mei` (rays past 90° have z <= 0), NaN where a pixel has no ray (outside
        the image circle of the model)."""
        uv = np.asarray(uv, dtype=np.float64)
        K = self.K
        y = (uv[..., 1] - K[1, 2]) / K[1, 1]
        x = (uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
        xy = self.undistort(np.stack([x, y], axis=-1))
        if self.model == "mei":
            return self._unit_sphere(xy)
        return np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)

    def _unit_sphere(self, m: np.ndarray) -> np.ndarray:
        """Inverse of the `mei` sphere-to-plane step: plane points (N, 2) -> unit rays (N, 3), NaN off its image."""
        xi = self.xi
        r2 = (m * m).sum(axis=-1)
        disc = 1.0 + (1.0 - xi * xi) * r2
        f = (xi + np.sqrt(np.maximum(disc, 0.0))) / (1.0 + r2)
        rays = np.concatenate([f[..., None] * m, (f - xi)[..., None]], axis=-1)
        # the fold (disc = 0) is where z_s = -sphere_limit: `project` maps nothing beyond it
        off = (disc < 0) | ~(rays[..., 2] > -self.sphere_limit + 1e-9) | ~np.isfinite(rays).all(axis=-1)
        rays[off] = np.nan
        return rays

    def in_image(self, uv: np.ndarray) -> np.ndarray:
        """Pixels whose nearest pixel centre lies inside the image."""
        return ((uv[..., 0] >= -0.5) & (uv[..., 0] < self.width - 0.5)
                & (uv[..., 1] >= -0.5) & (uv[..., 1] < self.height - 0.5))

    def pixel_centers(self, stride: int = 1) -> np.ndarray:
        """(H*W, 2) pixel-centre coordinates, row-major, (u, v) = (col, row)."""
        v, u = np.mgrid[0 : self.height : stride, 0 : self.width : stride]
        return np.stack([u.ravel(), v.ravel()], axis=-1).astype(np.float64)

    def scaled(self, factor: float) -> CameraModel:
        """The same camera for an image resized by `factor` (e.g. 0.5 for --downscale 2)."""
        # Scale about the image corner (-0.5, -0.5) so pixel areas, not centres, line up.
        K = self.K.copy()
        K[:2] *= factor
        K[0, 2] = (self.K[0, 2] + 0.5) * factor - 0.5
        K[1, 2] = (self.K[1, 2] + 0.5) * factor - 0.5
        return CameraModel(round(self.width * factor), round(self.height * factor), K, self.model, self.distortion)

    def downscaled(self, factor: int) -> CameraModel:
        """The camera of the image cropped to a multiple of `factor` (right and bottom) and averaged over
        `factor` x `factor` blocks: block (c, r) covers pixels c*f .. c*f+f-1, whose mean centre maps to (c, r),
        so u' = (u + 0.5) / f - 0.5 (distortion acts on normalised coordinates and is unchanged)."""
        factor = int(factor)
        if factor == 1:
            return self
        width, height = self.width // factor, self.height // factor
        if factor < 1 or width < 1 or height < 1:
            raise DriveposeError(f"downscale {factor} leaves no pixel of a {self.width}x{self.height} image",
                                 "camera", "use a smaller downscale (an integer >= 1)")
        K = np.array(self.K, dtype=np.float64)
        K[:2] /= factor
        K[0, 2] = (self.K[0, 2] + 0.5) / factor - 0.5
        K[1, 2] = (self.K[1, 2] + 0.5) / factor - 0.5
        return CameraModel(width, height, K, self.model, self.distortion)
