"""A format-faithful tiny PandaSet sequence, generated from a known rig and trajectory (datasets.md §3).

```
<root>/<seq>/LICENSE.txt
  camera/<cam>/{00.jpg ..., intrinsics.json, poses.json, timestamps.json}
  lidar/{00.pkl.gz ..., poses.json, timestamps.json}   pickled DataFrames x,y,z,i,t,d (world frame), index 'index'
  annotations/cuboids/{00.pkl.gz ...}                  the 17 cuboid columns, world frame, yaw about z
  meta/{gps.json, timestamps.json}
```
poses.json = T_world_from_sensor as {"position": {x,y,z}, "heading": {w,x,y,z}}; timestamps are float seconds
(microsecond-exact decimals). The trajectory is linear in translation and turns about a fixed axis at a constant
rate, so linear + SLERP interpolation between frames is exact and the camera poses at their own timestamps are known
exactly. `left_camera` has a known per-frame jitter (the rig is not perfectly rigid).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

T0_NS = 1_557_540_000_123_456_000  # microsecond-exact, like the dataset's float seconds
FRAME_NS = 100_000_000
LIDAR_JITTER_US = (0, 13, -7, 21, 4, -9)  # the LiDAR is not exactly periodic
CAMERA_OFFSET_NS = {"front_camera": 0, "left_camera": 45_000_000}  # left is 45 ms after each sweep
VELOCITY = np.array([8.0, 1.0, 0.1])  # m/s, world frame
YAW_RATE = 0.2  # rad/s about world z
ORIGIN = np.array([230.0, -41.0, 12.5])
R_TILT = Rotation.from_euler("xy", [1.5, -2.0], degrees=True).as_matrix()  # the LiDAR is mounted slightly tilted
R_LIDAR_FROM_FORWARD_CAMERA = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # OpenCV -> x fwd
WIDTH, HEIGHT = 16, 12
MOVING_SIZE = np.array([4.0, 2.0, 1.6])
STATIC_SIZE = np.array([4.5, 1.9, 1.5])
JITTER_AXIS = np.array([0.3, 0.9, 0.2]) / np.linalg.norm([0.3, 0.9, 0.2])
LEFT_JITTER = (1.0, 0.0, -1.0, 1.0, 0.0, -1.0)  # x 0.2 deg about JITTER_AXIS, x 1 cm along camera x


def make(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def rz(a: float) -> np.ndarray:
    return Rotation.from_euler("z", a).as_matrix()


def T_world_from_lidar(t_ns: int) -> np.ndarray:
    s = (int(t_ns) - T0_NS) * 1e-9
    return make(rz(0.3 + YAW_RATE * s) @ R_TILT, ORIGIN + VELOCITY * s)


def T_lidar_from_camera(name: str) -> np.ndarray:
    if name == "front_camera":
        return make(R_LIDAR_FROM_FORWARD_CAMERA, [0.45, 0.02, -0.31])
    return make(rz(np.pi / 2) @ R_LIDAR_FROM_FORWARD_CAMERA, [0.05, 0.41, -0.28])  # looks left


def camera_jitter(name: str, frame: int) -> np.ndarray:
    if name != "left_camera":
        return np.eye(4)
    s = LEFT_JITTER[frame]
    return make(Rotation.from_rotvec(JITTER_AXIS * np.radians(0.2 * s)).as_matrix(), [0.01 * s, 0.0, 0.0])


def K_of(name: str) -> np.ndarray:
    f = 0.8 * WIDTH if name == "front_camera" else 0.7 * WIDTH
    return np.array([[f, 0.0, 7.3], [0.0, f * 1.01, 5.6], [0.0, 0.0, 1.0]])


def moving_box_pose(t_ns: int) -> np.ndarray:
    """The moving car (uuid 'car-A'): 12 m ahead of the start, driving with the ego car (linear in time)."""
    s = (int(t_ns) - T0_NS) * 1e-9
    centre = T_world_from_lidar(T0_NS)[:3, :3] @ np.array([12.0, 0.0, -0.8]) + ORIGIN + VELOCITY * s
    return make(rz(0.3), centre)


STATIC_POSE = make(rz(1.2), ORIGIN + np.array([3.0, 25.0, -0.9]))


def seconds_text(ns: int) -> float:
    """The float whose shortest repr is ns / 1e9 written out (how the dataset's JSON stores seconds)."""
    return float(f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}")


@dataclass
class PandaSetTruth:
    root: Path
    seq: str
    lidar_ns: np.ndarray
    camera_ns: dict[str, np.ndarray]
    cameras: tuple[str, ...]
    points_sensor: list[np.ndarray] = field(default_factory=list)  # (N, 3) per frame, all points
    on_moving: list[np.ndarray] = field(default_factory=list)  # (N,) bool: points on the moving car
    device: list[np.ndarray] = field(default_factory=list)
    intensity: list[np.ndarray] = field(default_factory=list)
    time_offset_s: list[np.ndarray] = field(default_factory=list)

    @property
    def seq_dir(self) -> Path:
        return self.root / self.seq

    def T_world_from_camera(self, name: str, frame: int) -> np.ndarray:
        """The dataset's own camera pose (with the jitter of left_camera)."""
        t = int(self.camera_ns[name][frame])
        return T_world_from_lidar(t) @ T_lidar_from_camera(name) @ camera_jitter(name, frame)

    def points_world(self, frame: int) -> np.ndarray:
        return (self.points_sensor[frame] @ T_world_from_lidar(self.lidar_ns[frame])[:3, :3].T
                + T_world_from_lidar(self.lidar_ns[frame])[:3, 3])


def _write_json(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))


def _poses(T: list[np.ndarray]) -> list[dict]:
    out = []
    for M in T:
        x, y, z, w = Rotation.from_matrix(M[:3, :3]).as_quat()
        out.append({"position": {"x": float(M[0, 3]), "y": float(M[1, 3]), "z": float(M[2, 3])},
                    "heading": {"w": float(w), "x": float(x), "y": float(y), "z": float(z)}})
    return out


def _cuboid_row(uuid: str, label: str, T: np.ndarray, size: np.ndarray, stationary: bool, sibling: str,
                sensor_id: int, motion: str) -> dict:
    yaw = float(np.arctan2(T[1, 0], T[0, 0]))
    return {"uuid": uuid, "label": label, "yaw": yaw, "stationary": stationary, "camera_used": 0,
            "position.x": T[0, 3], "position.y": T[1, 3], "position.z": T[2, 3],
            "dimensions.x": size[0], "dimensions.y": size[1], "dimensions.z": size[2],
            "attributes.object_motion": motion, "cuboids.sibling_id": sibling, "cuboids.sensor_id": sensor_id,
            "attributes.pedestrian_behavior": None, "attributes.pedestrian_age": None,
            "attributes.rider_status": None}


def make_pandaset(root: Path, seq: str = "001", frames: int = 4, seed: int = 0,
                  cameras: tuple[str, ...] = ("front_camera", "left_camera")) -> PandaSetTruth:
    import pandas as pd
    from PIL import Image

    rng = np.random.default_rng(seed)
    seq_dir = Path(root) / seq
    lidar_ns = np.array([T0_NS + i * FRAME_NS + LIDAR_JITTER_US[i] * 1000 for i in range(frames)], np.int64)
    camera_ns = {c: lidar_ns + CAMERA_OFFSET_NS[c] for c in cameras}
    truth = PandaSetTruth(Path(root), seq, lidar_ns, camera_ns, tuple(cameras))
    (seq_dir / "LICENSE.txt").parent.mkdir(parents=True, exist_ok=True)
    (seq_dir / "LICENSE.txt").write_text("fixture\n")

    # --- LiDAR: world-frame points in pickled DataFrames ------------------------------------------------------
    _write_json(seq_dir / "lidar" / "poses.json", _poses([T_world_from_lidar(t) for t in lidar_ns]))
    _write_json(seq_dir / "lidar" / "timestamps.json", [seconds_text(t) for t in lidar_ns])
    for i, t in enumerate(lidar_ns):
        T_wl = T_world_from_lidar(t)
        T_box = moving_box_pose(t)
        pts = rng.uniform([-20, -20, -2], [20, 20, 3], size=(60, 3))
        local = (pts - (np.linalg.inv(T_wl) @ T_box)[:3, 3]) @ (np.linalg.inv(T_wl) @ T_box)[:3, :3]
        far = (np.abs(local) > MOVING_SIZE / 2 + 1.2).any(axis=1)  # keep random points clear of the car
        pts = pts[far][:40]
        on_car = rng.uniform(-0.4, 0.4, size=(6, 3)) * MOVING_SIZE  # inside the moving car
        car_world = on_car @ T_box[:3, :3].T + T_box[:3, 3]
        car_sensor = (car_world - T_wl[:3, 3]) @ T_wl[:3, :3]
        sensor = np.concatenate([pts, car_sensor])
        world = sensor @ T_wl[:3, :3].T + T_wl[:3, 3]
        device = np.r_[np.zeros(30), np.ones(len(sensor) - 30)].astype(np.int64)
        intensity = rng.integers(0, 256, len(sensor)).astype(np.float64)
        dt = rng.uniform(-0.05, 0.05, len(sensor))
        df = pd.DataFrame({"x": world[:, 0], "y": world[:, 1], "z": world[:, 2], "i": intensity,
                           "t": t * 1e-9 + dt, "d": device})
        df.index.name = "index"
        df.to_pickle(seq_dir / "lidar" / f"{i:02d}.pkl.gz")
        truth.points_sensor.append(sensor)
        truth.on_moving.append(np.r_[np.zeros(len(pts), bool), np.ones(len(car_sensor), bool)])
        truth.device.append(device)
        truth.intensity.append(intensity)
        truth.time_offset_s.append(dt)

    # --- cameras: tiny JPEGs, OpenCV-axes poses at each camera's own timestamp --------------------------------
    for c in cameras:
        folder = seq_dir / "camera" / c
        K = K_of(c)
        _write_json(folder / "intrinsics.json", {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]})
        _write_json(folder / "timestamps.json", [seconds_text(t) for t in camera_ns[c]])
        _write_json(folder / "poses.json", _poses([truth.T_world_from_camera(c, i) for i in range(frames)]))
        for i in range(frames):
            rgb = rng.integers(0, 256, size=(HEIGHT, WIDTH, 3), dtype=np.uint8)
            Image.fromarray(rgb).save(folder / f"{i:02d}.jpg", quality=95)

    # --- cuboids: one parked car, one moving car annotated twice (both LiDARs, siblings) ---------------------
    for i, t in enumerate(lidar_ns):
        rows = [_cuboid_row("static-car", "Car", STATIC_POSE, STATIC_SIZE, True, "-", -1, "Parked"),
                _cuboid_row("car-A", "Car", moving_box_pose(t), MOVING_SIZE, False, "car-B", 0, "Moving")]
        if i in (1, 2):  # the PandarGT twin, 5 cm off, in two frames
            T_twin = moving_box_pose(t)
            T_twin[:3, 3] += [0.05, 0.0, 0.0]
            rows.append(_cuboid_row("car-B", "Car", T_twin, MOVING_SIZE, False, "car-A", 1, "Moving"))
        df = pd.DataFrame(rows)
        (seq_dir / "annotations" / "cuboids").mkdir(parents=True, exist_ok=True)
        df.to_pickle(seq_dir / "annotations" / "cuboids" / f"{i:02d}.pkl.gz")

    _write_json(seq_dir / "meta" / "timestamps.json", [seconds_text(t) for t in lidar_ns])
    _write_json(seq_dir / "meta" / "gps.json", [{"lat": 37.77 + 1e-5 * i, "long": -122.4, "height": 10.0,
                                                "xvel": 8.0, "yvel": 1.0} for i in range(frames)])
    return truth


def truth_boxes(truth: PandaSetTruth):
    """The de-duplicated boxes the adapter should produce (drivepose.model.Boxes)."""
    from drivepose.model import Boxes

    t = truth.lidar_ns
    n = len(t)
    return Boxes(np.r_[t, t].astype(np.int64), np.r_[np.zeros(n), np.ones(n)].astype(np.int64),
                 np.stack([moving_box_pose(x) for x in t] + [STATIC_POSE] * n),
                 np.stack([MOVING_SIZE] * n + [STATIC_SIZE] * n), np.r_[np.ones(n, bool), np.zeros(n, bool)],
                 np.array(["Car"] * (2 * n)))
