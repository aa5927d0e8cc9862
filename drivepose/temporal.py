"""When each pixel and each LiDAR point was captured, relative to its frame's timestamp.

A frame's timestamp says when the sensor *meant* to capture it. Three things move the real capture time:

- a per-sensor time offset `dt` (`PoseSet.time_offsets_ns`, part of the calibration like `T_rig_from_sensor`):
  the whole frame was taken at `t + dt`;
- a rolling-shutter camera (`Sensor.readout_ns` > 0) exposes its rows (or columns) one after the other; the frame
  timestamp is the time of the middle line, so row `v` of a top-to-bottom shutter is taken
  `(v / height - 0.5) * readout` after it (a global shutter is the `readout_ns` = 0 case);
- a LiDAR sweep that is not motion-compensated (`Sensor.motion_compensated` false) holds each point in the sensor
  frame of the instant it was measured: a `time_offset_s` column gives that instant relative to the frame
  timestamp, or, for a spinning LiDAR (`Sensor.spin_period_ns` > 0), its azimuth does.

`PoseSet.T_world_from_sensor(sensor, t, within_frame_s)` evaluates the pose at `t + dt + within_frame_s`: every
projection in drivepose goes through it, so a time offset or a shutter changes every stage the same way.
"""
from __future__ import annotations

import math

import numpy as np

from .errors import DriveposeError
from .geometry import se3

READOUT_DIRECTIONS = ("top_to_bottom", "bottom_to_top", "left_to_right", "right_to_left")
POINT_TIME_COLUMN = "time_offset_s"


def line_time_offsets_s(sensor, u_px: np.ndarray, v_px: np.ndarray) -> np.ndarray:
    """Capture time (s, relative to the frame timestamp, before `dt`) of pixels at (u, v) of a camera image.

    Pixel coordinates follow the OpenCV convention (centre of the top-left pixel at 0, 0). Zero for a global
    shutter."""
    u = np.asarray(u_px, dtype=np.float64)
    v = np.asarray(v_px, dtype=np.float64)
    readout_s = float(getattr(sensor, "readout_ns", 0) or 0) * 1e-9
    if readout_s == 0.0:
        return np.zeros(np.broadcast(u, v).shape)
    direction = sensor.readout_direction
    if direction in ("top_to_bottom", "bottom_to_top"):
        fraction = (v + 0.5) / float(sensor.height)
    else:
        fraction = (u + 0.5) / float(sensor.width)
    if direction in ("bottom_to_top", "right_to_left"):
        fraction = 1.0 - fraction
    return (fraction - 0.5) * readout_s


def point_time_offsets_s(sensor, points: np.ndarray) -> np.ndarray | None:
    """Capture time (s, relative to the frame timestamp) of each point of a scan, or None when the sensor's
    points all share the frame's instant (a motion-compensated scan).

    The `time_offset_s` column wins where a scan has one. A spinning LiDAR without it derives the time from the
    azimuth: the spin starts at `spin_start_azimuth_rad` (angle of atan2(y, x) in the sensor frame) half a period
    before the timestamp and turns counter-clockwise seen from above (`spin_direction` +1) or clockwise (-1)."""
    if getattr(sensor, "motion_compensated", True):
        return None
    columns = tuple(sensor.point_columns)
    if POINT_TIME_COLUMN in columns:
        return np.asarray(points[:, columns.index(POINT_TIME_COLUMN)], dtype=np.float64)
    period_s = float(sensor.spin_period_ns or 0) * 1e-9
    if period_s <= 0.0:
        raise DriveposeError(f"LiDAR {sensor.name} is not motion-compensated but its points have no time",
                             f"sensor {sensor.name}",
                             f"give the scans a {POINT_TIME_COLUMN!r} column, or the spin period (spin_period_ns)")
    azimuth = np.arctan2(points[:, 1], points[:, 0]).astype(np.float64)
    turned = np.mod(sensor.spin_direction * (azimuth - sensor.spin_start_azimuth_rad), 2.0 * math.pi)
    return (turned / (2.0 * math.pi) - 0.5) * period_s


def deskew(points: np.ndarray, times_s: np.ndarray | None, pose_set, sensor: str, timestamp_ns: int,
           outside: str = "extrapolate", motion_window_s: float = 0.0) -> np.ndarray:
    """Points (N, >= 3) measured at `timestamp_ns + times_s` in the moving sensor frame -> the same points in the
    sensor frame at `timestamp_ns` (extra columns are kept), with `pose_set`'s trajectory and time offset.

    The one function that motion-compensates a sweep: the trajectory refinement, the LiDAR metrics and the
    exports call it with the pose set they evaluate. `times_s` None returns the points unchanged.
    `motion_window_s` > 0 moves the points with the sensor's mean motion over `timestamp_ns` +- that window (a
    constant velocity and rotation rate, `mean_motion`) instead of the trajectory's own interpolation: per-frame
    pose noise of a few centimetres, which the interpolation between neighbouring frames carries into every sweep,
    then averages out."""
    if times_s is None or len(points) == 0:
        return points
    times_s = np.asarray(times_s, dtype=np.float64)
    # Points are grouped on a time grid (0.1 ms, 1 mm at 10 m/s): one interpolation per group, not per point.
    bins = np.round(times_s * 1e4).astype(np.int64)
    keys, inverse = np.unique(bins, return_inverse=True)
    if motion_window_s > 0:
        T_frame_from_point_time = mean_motion(pose_set, sensor, timestamp_ns, keys * 1e-4, motion_window_s, outside)
    else:
        stamps = np.full(len(keys), int(timestamp_ns), dtype=np.int64)
        T_world_from_point_time = pose_set.T_world_from_sensor(sensor, stamps, outside=outside,
                                                               within_frame_s=keys * 1e-4)
        T_world_from_frame = pose_set.T_world_from_sensor(sensor, int(timestamp_ns), outside=outside)[0]
        T_frame_from_point_time = se3.inverse(T_world_from_frame) @ T_world_from_point_time  # (K, 4, 4)
    T = T_frame_from_point_time[inverse.reshape(-1)]
    xyz = np.einsum("nij,nj->ni", T[:, :3, :3], points[:, :3].astype(np.float64)) + T[:, :3, 3]
    out = np.array(points, copy=True)
    out[:, :3] = xyz.astype(points.dtype)
    return out


def mean_motion(pose_set, sensor: str, timestamp_ns: int, within_s: np.ndarray, window_s: float,
                outside: str = "extrapolate") -> np.ndarray:
    """(K, 4, 4) T_frame_from_time of `sensor` at `timestamp_ns` + `within_s` under its mean motion over
    `timestamp_ns` +- `window_s`: the velocity and the rotation rate between the poses at the window's ends, in the
    frame at `timestamp_ns` (first order in the rotation: a 100 ms sweep turns by a degree or two)."""
    from scipy.spatial.transform import Rotation

    half = int(round(window_s * 1e9))
    stamps = np.array([timestamp_ns - half, timestamp_ns, timestamp_ns + half], dtype=np.int64)
    T_a, T_t, T_b = pose_set.T_world_from_sensor(sensor, stamps, outside=outside)
    velocity = T_t[:3, :3].T @ (T_b[:3, 3] - T_a[:3, 3]) / (2 * window_s)
    rate = Rotation.from_matrix(T_a[:3, :3].T @ T_b[:3, :3]).as_rotvec() / (2 * window_s)
    within_s = np.asarray(within_s, dtype=np.float64)[:, None]
    return se3.from_rotvec_translation(within_s * rate, within_s * velocity)
