"""The street's centreline and the ego vehicle's drive along it.

The road is parametrised by arc length `s` (metres along the horizontal centreline) and lateral offset `y`
(metres, positive to the left). The heading is a sum of slow sinusoids (curves with radius >= ~25 m), the height a
slope plus a slow bump, so a drive has curves, slope and (from the speed profile) speed changes.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from drivepose.geometry import se3

LANE_WIDTH = 3.5  # two driving lanes, one each way; right-hand traffic
PARKING_WIDTH = 2.2
ROAD_HALF_WIDTH = LANE_WIDTH + PARKING_WIDTH  # kerb line
SIDEWALK_WIDTH = 3.0
FACADE_OFFSET = ROAD_HALF_WIDTH + SIDEWALK_WIDTH  # building line (plus a per-building setback)
CURB_HEIGHT = 0.15
EGO_LANE_Y = -LANE_WIDTH / 2


class Road:
    """Centreline `c(s)` in world coordinates with analytic heading and height."""

    def __init__(self, rng: np.random.Generator, s_min: float, s_max: float, step: float = 0.01):
        self.s_min, self.s_max = float(s_min), float(s_max)
        # heading theta(s) = theta0 + sum A_i sin(2 pi s / L_i + phi_i)
        self.theta0 = float(rng.uniform(-np.pi, np.pi))
        self.h_amp = np.array([rng.uniform(0.15, 0.30), rng.uniform(0.04, 0.08)])
        self.h_len = np.array([rng.uniform(70.0, 110.0), rng.uniform(35.0, 50.0)])
        self.h_phase = rng.uniform(0, 2 * np.pi, 2)
        # height z(s) = z0 + g s + B (sin(2 pi s / M + psi) - sin(psi))
        self.grade = float(rng.uniform(-0.02, 0.02))
        self.bump = float(rng.uniform(0.2, 0.45))
        self.bump_len = float(rng.uniform(60.0, 100.0))
        self.bump_phase = float(rng.uniform(0, 2 * np.pi))
        self.origin = np.array([rng.uniform(-200, 200), rng.uniform(-200, 200), 0.0])
        # centreline by integrating the heading on a fine grid (trapezoid), anchored at c(0) = origin
        self._s = np.arange(self.s_min, self.s_max + step, step)
        th = self.heading(self._s)
        dx, dy = np.cos(th), np.sin(th)
        ds = np.diff(self._s)
        x = np.concatenate([[0.0], np.cumsum(0.5 * (dx[1:] + dx[:-1]) * ds)])
        y = np.concatenate([[0.0], np.cumsum(0.5 * (dy[1:] + dy[:-1]) * ds)])
        x0, y0 = np.interp(0.0, self._s, x), np.interp(0.0, self._s, y)
        self._x = x - x0 + self.origin[0]
        self._y = y - y0 + self.origin[1]

    # --- analytic pieces
    def heading(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        return self.theta0 + (self.h_amp * np.sin(2 * np.pi * s[..., None] / self.h_len + self.h_phase)).sum(-1)

    def heading_rate(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        w = 2 * np.pi / self.h_len
        return (self.h_amp * w * np.cos(w * s[..., None] + self.h_phase)).sum(-1)

    def height(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        w = 2 * np.pi / self.bump_len
        return self.origin[2] + self.grade * s + self.bump * (np.sin(w * s + self.bump_phase) - np.sin(self.bump_phase))

    def height_rate(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        w = 2 * np.pi / self.bump_len
        return self.grade + self.bump * w * np.cos(w * s + self.bump_phase)

    # --- points
    def point(self, s: np.ndarray, y: np.ndarray | float = 0.0, dz: np.ndarray | float = 0.0) -> np.ndarray:
        """World points (..., 3) at arc length s, lateral offset y (left), height dz above the road."""
        s = np.asarray(s, dtype=np.float64)
        y = np.broadcast_to(np.asarray(y, dtype=np.float64), s.shape)
        th = self.heading(s)
        cx, cy = np.interp(s, self._s, self._x), np.interp(s, self._s, self._y)
        return np.stack([cx - y * np.sin(th), cy + y * np.cos(th), self.height(s) + dz], axis=-1)

    def frame(self, s: np.ndarray, y: np.ndarray | float = 0.0, dy_ds: np.ndarray | float = 0.0,
              backwards: bool = False) -> np.ndarray:
        """(..., 4, 4) `T_world_from_x` of a vehicle-like frame on the road surface at (s, y): x along the path
        (including slope, i.e. pitch), y left, z up; `backwards` drives towards decreasing s."""
        s = np.asarray(s, dtype=np.float64)
        y = np.broadcast_to(np.asarray(y, dtype=np.float64), s.shape)
        dy_ds = np.broadcast_to(np.asarray(dy_ds, dtype=np.float64), s.shape)
        th = self.heading(s)
        tangent = np.stack([np.cos(th), np.sin(th)], -1)
        normal = np.stack([-np.sin(th), np.cos(th)], -1)
        # d/ds [c(s) + y(s) n(s)] = c' (1 - y theta') + y' n
        d_xy = tangent * (1.0 - y * self.heading_rate(s))[..., None] + normal * dy_ds[..., None]
        horizontal = np.linalg.norm(d_xy, axis=-1)
        yaw = np.arctan2(d_xy[..., 1], d_xy[..., 0])
        pitch = -np.arctan2(self.height_rate(s), horizontal)  # nose up on an uphill slope
        if backwards:
            yaw = yaw + np.pi
            pitch = -pitch
        R = Rotation.from_euler("ZYX", np.stack([yaw, pitch, np.zeros_like(yaw)], -1).reshape(-1, 3)).as_matrix()
        return se3.make(R.reshape(s.shape + (3, 3)), self.point(s, y))


class SpeedProfile:
    """Arc length as a function of normalised time tau in [0, 1]: speed 1 + a sin(2 pi f tau + phi), rescaled so
    that s(0) = 0 and s(1) = length."""

    def __init__(self, rng: np.random.Generator, length_m: float):
        self.length = float(length_m)
        self.a = float(rng.uniform(0.2, 0.35))
        self.f = float(rng.uniform(0.7, 1.3))
        self.phi = float(rng.uniform(0, 2 * np.pi))
        self._norm = self._raw(1.0)

    def _raw(self, tau):
        w = 2 * np.pi * self.f
        return tau - self.a / w * (np.cos(w * tau + self.phi) - np.cos(self.phi))

    def __call__(self, tau: np.ndarray) -> np.ndarray:
        return self.length * self._raw(np.asarray(tau, dtype=np.float64)) / self._norm


class EgoPath:
    """The ego vehicle's lateral position in its lane: a gentle weave around the lane centre."""

    def __init__(self, rng: np.random.Generator):
        self.amp = float(rng.uniform(0.1, 0.25))
        self.wavelength = float(rng.uniform(30.0, 45.0))
        self.phase = float(rng.uniform(0, 2 * np.pi))
        self.roll_amp = np.radians(float(rng.uniform(0.1, 0.4)))
        self.roll_wavelength = float(rng.uniform(15.0, 25.0))
        self.roll_phase = float(rng.uniform(0, 2 * np.pi))

    def lateral(self, s):
        return EGO_LANE_Y + self.amp * np.sin(2 * np.pi * np.asarray(s) / self.wavelength + self.phase)

    def lateral_rate(self, s):
        w = 2 * np.pi / self.wavelength
        return self.amp * w * np.cos(w * np.asarray(s) + self.phase)

    def roll(self, s):
        return self.roll_amp * np.sin(2 * np.pi * np.asarray(s) / self.roll_wavelength + self.roll_phase)

    def T_world_from_rig(self, road: Road, s: np.ndarray) -> np.ndarray:
        T = road.frame(s, self.lateral(s), self.lateral_rate(s))
        roll = Rotation.from_euler("X", np.atleast_1d(self.roll(s))[:, None]).as_matrix()
        T[..., :3, :3] = T[..., :3, :3] @ roll.reshape(T.shape[:-2] + (3, 3))
        return T
