"""A tiny nuScenes dataroot in the dataset's real layout and encodings, from a known rig and trajectory.

Built from the on-disk specification (shared/datasets.md, section 2), with its pitfalls:
- JSON tables only with the fields on disk: no load-time fields (`sample_data.channel`, `sample.data`,
  `sample.anns`, `sample_annotation.category_name`, `log.map_token`), `map.json` with `log_tokens` and a tiny PNG;
- quaternions w, x, y, z; integer microsecond timestamps; sizes w, l, h;
- keyframes (`samples/`, `is_key_frame`) and sweeps (`sweeps/`, `sample_token` = the *next* sample), per-channel
  `prev`/`next` chains, one ego_pose per sample_data (SE(2): z = 0, yaw only), a camera keyframe *before* the
  LiDAR keyframe, a radar sample_data at the same microsecond as the LiDAR's (duplicate ego-pose timestamps);
- LIDAR_TOP axes x right, y forward, z up; `.pcd.bin` float32 (N, 5) = x, y, z, intensity, ring; 16x8 JPEGs;
- two scenes in one log (scene selection), a moving car (`vehicle.moving`), a parked car and a moving pedestrian.

`lidar="structured"` writes dense scans of a straight street over a hill (`hill`: ground height = hill * s**2 at
distance s from the start, so the drive starts level and then climbs: true z and pitch) for KISS-ICP, while ego_pose
keeps SE(2) poses as nuScenes does.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image
from scipy.spatial.transform import Rotation

VERSION = "v1.0-mini"
LOGFILE = "n015-2018-07-24-11-22-45+0800"
T0_US = 1532402927_647951
W, H = 16, 8
FX = 10.0
CAR_SIZE_WLH = (1.9, 4.5, 1.6)
PED_SIZE_WLH = (0.7, 0.6, 1.8)
ATTRIBUTES = ("vehicle.moving", "vehicle.parked", "vehicle.stopped", "cycle.with_rider", "cycle.without_rider",
              "pedestrian.moving", "pedestrian.standing", "pedestrian.sitting_lying_down")


def token(*parts) -> str:
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def _rot(z=0.0, y=0.0, x=0.0) -> np.ndarray:
    return Rotation.from_euler("ZYX", [z, y, x]).as_matrix()


def _T(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _inv(T) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return _T(R.T, -R.T @ t)


def quat_wxyz(R) -> list[float]:
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return [float(v) for v in (q if q[0] >= 0 else -q)]


def T_of(record: dict) -> np.ndarray:
    w, x, y, z = record["rotation"]
    return _T(Rotation.from_quat([x, y, z, w]).as_matrix(), record["translation"])


R_EGO_FROM_OPENCV = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
CALIBRATION = {  # channel -> (T_ego_from_sensor, modality)
    "CAM_FRONT": (_T(_rot(0.010, 0.012, -0.006) @ R_EGO_FROM_OPENCV, [1.70, 0.016, 1.51]), "camera"),
    "CAM_BACK": (_T(_rot(np.pi + 0.008, -0.010, 0.004) @ R_EGO_FROM_OPENCV, [0.03, 0.004, 1.57]), "camera"),
    "LIDAR_TOP": (_T(_rot(-np.pi / 2 + 0.012, 0.004, -0.006), [0.985, 0.002, 1.84]), "lidar"),  # x right, y fwd
    "RADAR_FRONT": (_T(np.eye(3), [3.41, 0.0, 0.50]), "radar"),
}
K = np.array([[FX, 0.0, 7.5], [0.0, FX, 3.5], [0.0, 0.0, 1.0]])


@dataclass
class NuScenesTruth:
    root: Path
    version: str
    scenes: dict[str, str]  # name -> token
    calibration: dict[str, np.ndarray]  # channel -> T_ego_from_sensor
    sample_data: dict[str, list[dict]] = field(default_factory=dict)  # "scene/channel" -> records in time order
    ego: dict[str, np.ndarray] = field(default_factory=dict)  # sample_data token -> ego pose written (SE(2))
    true_ego: dict[str, np.ndarray] = field(default_factory=dict)  # sample_data token -> true 3D pose
    boxes: list[dict] = field(default_factory=list)  # per annotation: scene, instance, t_us, T_world_from_box, ...
    static_points_world: dict[str, np.ndarray] = field(default_factory=dict)  # LiDAR sd token -> (n, 3)
    car_points_world: dict[str, np.ndarray] = field(default_factory=dict)
    tables: dict[str, list] = field(default_factory=dict)

    def frames(self, scene: str, channel: str, keyframes_only: bool = True) -> list[dict]:
        return [sd for sd in self.sample_data[f"{scene}/{channel}"] if sd["is_key_frame"] or not keyframes_only]

    def T_world_from_sensor(self, sd: dict, channel: str) -> np.ndarray:
        return self.ego[sd["token"]] @ self.calibration[channel]

    def path(self, sd: dict) -> Path:
        return self.root / sd["filename"]


def _pcd_header(n: int) -> bytes:
    fields = "x y z dyn_prop id rcs vx vy vx_comp vy_comp is_quality_valid ambig_state x_rms y_rms invalid_state " \
             "pdh0 vx_rms vy_rms"
    k = len(fields.split())
    return (f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {fields}\n"
            f"SIZE {' '.join(['4'] * k)}\nTYPE {' '.join(['F'] * k)}\nCOUNT {' '.join(['1'] * k)}\n"
            f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n").encode()


def _structured_world(rng, yaw0: float, origin: np.ndarray, hill: float) -> np.ndarray:
    """A straight street over a hill (height hill * s**2): ground grid, poles and boxes (world coordinates)."""
    R = _rot(yaw0)
    pts = []
    for s in np.arange(-30, 90, 1.0):  # ground: z = hill * s**2 along the road
        for l in np.arange(-16, 16.1, 1.0):
            pts.append([s + rng.uniform(-0.3, 0.3), l + rng.uniform(-0.3, 0.3), 0.0])
    pts = np.array(pts)
    pts[:, 2] = hill * pts[:, 0] ** 2
    objs = []
    for _ in range(45):  # poles and boxes beside the road
        s, l = rng.uniform(-25, 85), rng.choice([-1, 1]) * rng.uniform(5, 15)
        if rng.uniform() < 0.6:
            z = rng.uniform(0, 4, 40)
            a = rng.uniform(0, 2 * np.pi, 40)
            objs.append(np.c_[s + 0.3 * np.cos(a), l + 0.3 * np.sin(a), hill * s * s + z])
        else:
            size = rng.uniform(1, 3, 3)
            p = rng.uniform(-0.5, 0.5, (120, 3))
            face = rng.integers(0, 3, 120)
            p[np.arange(120), face] = np.sign(p[np.arange(120), face]) * 0.5
            p = p * size + [s, l, hill * s * s + size[2] / 2]
            objs.append(p)
    local = np.concatenate([pts, *objs])
    return local @ R.T + origin


def make_nuscenes(root: Path, version: str = VERSION, seed: int = 0, lidar: str = "sparse", hill: float = 0.0,
                  lidar_sweeps: int = 1, camera_sweeps: int = 1, samples: tuple[int, int] = (3, 2),
                  speed_mps: float = 6.0, yaw_rate: float = 0.05) -> NuScenesTruth:
    """Write the fixture dataroot under `root`; returns the known values. `samples` = keyframes of each scene."""
    rng = np.random.default_rng(seed)
    root = Path(root)
    tdir = root / version
    tdir.mkdir(parents=True, exist_ok=True)
    origin = np.array([411.303, 1180.892, 0.0])
    yaw0 = 2.1

    def s_of(t_us):
        return (t_us - T0_US) * 1e-6

    def ego_pose(t_us) -> np.ndarray:  # SE(2), as nuScenes stores it
        s = s_of(t_us)
        yaw = yaw0 + yaw_rate * s
        if abs(yaw_rate) > 1e-12:
            p = np.array([np.sin(yaw) - np.sin(yaw0), -np.cos(yaw) + np.cos(yaw0), 0.0]) * speed_mps / yaw_rate
        else:
            p = speed_mps * s * np.array([np.cos(yaw0), np.sin(yaw0), 0.0])
        return _T(_rot(yaw), origin + p)

    def true_pose(t_us) -> np.ndarray:  # over the hill (structured world: straight road, yaw_rate 0)
        T = ego_pose(t_us)
        if hill:
            dist = speed_mps * s_of(t_us)
            T = _T(_rot(yaw0, -np.arctan(2 * hill * dist), 0.0), T[:3, 3] + [0, 0, hill * dist ** 2])
        return T

    def car_box(t_us) -> np.ndarray:  # drives ahead of the ego vehicle along the initial heading, constant velocity
        s = s_of(t_us)
        return _T(_rot(yaw0), origin + _rot(yaw0) @ np.array([13.0 + 4.5 * s, 0.3, 0.8]))

    parked_box = _T(_rot(yaw0 + 0.1), origin + _rot(yaw0) @ np.array([-10.0, -0.5, 0.8]))

    def ped_box(t_us) -> np.ndarray:
        s = s_of(t_us)
        return _T(_rot(yaw0 + np.pi / 2), origin + _rot(yaw0) @ np.array([25.0 + 6 * s, 3.0 - 1.2 * (s - 20), 0.9]))

    world = _structured_world(rng, yaw0, origin, hill) if lidar == "structured" else None

    log_token = token("log")
    tables: dict[str, list] = {name: [] for name in (
        "attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
        "sample_annotation", "sample_data", "scene", "sensor", "visibility")}
    tables["log"].append({"token": log_token, "logfile": LOGFILE, "vehicle": "n015", "date_captured": "2018-07-24",
                          "location": "singapore-onenorth"})
    map_file = f"maps/{token('map')}.png"
    (root / "maps").mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.zeros((4, 4), np.uint8)).save(root / map_file)
    tables["map"].append({"category": "semantic_prior", "token": token("map"), "filename": map_file,
                          "log_tokens": [log_token]})
    for name in ATTRIBUTES:
        tables["attribute"].append({"token": token("attr", name), "name": name, "description": name})
    for k, level in enumerate(("v0-40", "v40-60", "v60-80", "v80-100"), start=1):
        tables["visibility"].append({"description": f"visibility {level}", "token": str(k), "level": level})
    for k, name in enumerate(("vehicle.car", "human.pedestrian.adult")):
        tables["category"].append({"token": token("cat", name), "name": name, "description": name, "index": k})
    cs_token = {}
    for ch, (T, modality) in CALIBRATION.items():
        tables["sensor"].append({"token": token("sensor", ch), "channel": ch, "modality": modality})
        cs_token[ch] = token("cs", ch)
        tables["calibrated_sensor"].append({
            "token": cs_token[ch], "sensor_token": token("sensor", ch),
            "translation": [float(x) for x in T[:3, 3]], "rotation": quat_wxyz(T[:3, :3]),
            "camera_intrinsic": K.tolist() if modality == "camera" else []})

    truth = NuScenesTruth(root, version, {}, {ch: T for ch, (T, _) in CALIBRATION.items()}, tables=tables)
    instances = {"car": [], "parked": [], "ped": []}
    scene_names = ("scene-0061", "scene-0103")
    start_us = (T0_US, T0_US + 20_000_000)
    for si, (scene_name, n_samples, t_start) in enumerate(zip(scene_names, samples, start_us)):
        scene_token = token("scene", scene_name)
        truth.scenes[scene_name] = scene_token
        sample_ts = [t_start + k * 500_000 + int(rng.integers(-300, 300)) for k in range(n_samples)]
        sample_tok = [token("sample", scene_name, k) for k in range(n_samples)]
        for k in range(n_samples):
            tables["sample"].append({"token": sample_tok[k], "timestamp": sample_ts[k], "scene_token": scene_token,
                                     "prev": sample_tok[k - 1] if k else "",
                                     "next": sample_tok[k + 1] if k + 1 < n_samples else ""})
        tables["scene"].append({"token": scene_token, "log_token": log_token, "nbr_samples": n_samples,
                                "first_sample_token": sample_tok[0], "last_sample_token": sample_tok[-1],
                                "name": scene_name, "description": f"fixture scene {si}"})

        def stream(channel, offset_us, sweeps):
            """(timestamp, is_key_frame, sample index) of one channel."""
            out = []
            for k in range(n_samples):
                out.append((sample_ts[k] + offset_us, True, k))
                if k + 1 < n_samples:
                    for j in range(1, sweeps + 1):
                        frac = j / (sweeps + 1)
                        ts = int(round(sample_ts[k] + frac * (sample_ts[k + 1] - sample_ts[k]))) + offset_us
                        out.append((ts, False, k + 1))
            return out

        timeline = {"LIDAR_TOP": stream("LIDAR_TOP", 0, lidar_sweeps),
                    "CAM_FRONT": stream("CAM_FRONT", 12_345, camera_sweeps),
                    "CAM_BACK": stream("CAM_BACK", -23_456, camera_sweeps),
                    "RADAR_FRONT": stream("RADAR_FRONT", 0, 1)}
        for ch, events in timeline.items():
            records = []
            for j, (ts, key, k) in enumerate(events):
                sd_token = token("sd", scene_name, ch, j)
                ep_token = token("ego", scene_name, ch, j)
                T_ego = ego_pose(ts)
                truth.ego[sd_token] = T_ego
                truth.true_ego[sd_token] = true_pose(ts)
                tables["ego_pose"].append({"token": ep_token, "timestamp": ts,
                                           "rotation": quat_wxyz(T_ego[:3, :3]),
                                           "translation": [float(x) for x in T_ego[:3, 3]]})
                modality = CALIBRATION[ch][1]
                ext = {"camera": "jpg", "lidar": "pcd.bin", "radar": "pcd"}[modality]
                folder = "samples" if key else "sweeps"
                filename = f"{folder}/{ch}/{LOGFILE}__{ch}__{ts}.{ext}"
                records.append({"token": sd_token, "sample_token": sample_tok[k], "ego_pose_token": ep_token,
                                "calibrated_sensor_token": cs_token[ch], "timestamp": ts,
                                "fileformat": "jpg" if modality == "camera" else "pcd", "is_key_frame": key,
                                "height": H if modality == "camera" else 0, "width": W if modality == "camera" else 0,
                                "filename": filename, "prev": "", "next": ""})
            for j, rec in enumerate(records):
                rec["prev"] = records[j - 1]["token"] if j else ""
                rec["next"] = records[j + 1]["token"] if j + 1 < len(records) else ""
            tables["sample_data"].extend(records)
            truth.sample_data[f"{scene_name}/{ch}"] = records

        # annotations: scene 0 has the moving car and the parked car, scene 1 the walking pedestrian
        objects = [("car", car_box, CAR_SIZE_WLH, "vehicle.car", "vehicle.moving"),
                   ("parked", lambda t: parked_box, CAR_SIZE_WLH, "vehicle.car", "vehicle.parked")] if si == 0 else \
            [("ped", ped_box, PED_SIZE_WLH, "human.pedestrian.adult", "pedestrian.moving")]
        for key, box_fn, size, cat, attr in objects:
            inst_token = token("instance", scene_name, key)
            ann_tokens = [token("ann", scene_name, key, k) for k in range(n_samples)]
            for k in range(n_samples):
                B = box_fn(sample_ts[k])
                tables["sample_annotation"].append({
                    "token": ann_tokens[k], "sample_token": sample_tok[k], "instance_token": inst_token,
                    "visibility_token": "4", "attribute_tokens": [token("attr", attr)],
                    "translation": [float(x) for x in B[:3, 3]], "size": list(size), "rotation": quat_wxyz(B[:3, :3]),
                    "prev": ann_tokens[k - 1] if k else "", "next": ann_tokens[k + 1] if k + 1 < n_samples else "",
                    "num_lidar_pts": 6, "num_radar_pts": 0})
                truth.boxes.append({"scene": scene_name, "instance": inst_token, "t_us": sample_ts[k],
                                    "T_world_from_box": B, "size_lwh": (size[1], size[0], size[2]),
                                    "moving": attr in ("vehicle.moving", "pedestrian.moving"), "category": cat})
            tables["instance"].append({"token": inst_token, "category_token": token("cat", cat),
                                       "nbr_annotations": n_samples, "first_annotation_token": ann_tokens[0],
                                       "last_annotation_token": ann_tokens[-1]})
            instances[key].append(inst_token)

        # files
        for ch in timeline:
            for rec in truth.sample_data[f"{scene_name}/{ch}"]:
                path = root / rec["filename"]
                path.parent.mkdir(parents=True, exist_ok=True)
                modality = CALIBRATION[ch][1]
                if modality == "camera":
                    v, u = np.mgrid[0:H, 0:W]
                    img = np.stack([u * 16 % 256, v * 32 % 256, np.full_like(u, rec["timestamp"] % 256)], -1)
                    Image.fromarray(img.astype(np.uint8)).save(path, quality=95)
                elif modality == "radar":
                    path.write_bytes(_pcd_header(2) + np.zeros((2, 18), "<f4").tobytes())
                else:
                    T_world_lidar = truth.true_ego[rec["token"]] @ CALIBRATION["LIDAR_TOP"][0]
                    T_lidar_world = _inv(T_world_lidar)
                    if world is not None:
                        d = np.linalg.norm(world[:, :2] - T_world_lidar[:2, 3], axis=1)
                        pts = world[d < 40.0] + rng.normal(0, 0.01, (int((d < 40.0).sum()), 3))
                        is_car = np.zeros(len(pts), bool)
                    else:
                        B = car_box(rec["timestamp"]) if si == 0 else None
                        mover = (B, np.array([4.5, 1.9, 1.6])) if si == 0 else \
                            (ped_box(rec["timestamp"]), np.array([0.6, 0.7, 1.8]))
                        static = []
                        while len(static) < 14:
                            offset = rng.uniform([-20, -20, -1.5], [20, 20, 3])
                            p = T_world_lidar[:3, :3] @ offset + T_world_lidar[:3, 3]
                            M = _inv(mover[0])
                            if np.any(np.abs(M[:3, :3] @ p + M[:3, 3]) > mover[1] / 2 + 3.0):
                                static.append(p)
                        car = (rng.uniform(-0.4, 0.4, (6, 3)) * [4.5, 1.9, 1.6]) @ B[:3, :3].T + B[:3, 3] \
                            if B is not None else np.zeros((0, 3))
                        pts = np.concatenate([np.array(static), car])
                        is_car = np.r_[np.zeros(len(static), bool), np.ones(len(car), bool)]
                    local = pts @ T_lidar_world[:3, :3].T + T_lidar_world[:3, 3]
                    scan = np.c_[local, rng.uniform(0, 255, len(local)), rng.integers(0, 32, len(local))]
                    scan.astype("<f4").tofile(path)
                    truth.static_points_world[rec["token"]] = pts[~is_car]
                    truth.car_points_world[rec["token"]] = pts[is_car]

    for name, rows in tables.items():
        (tdir / f"{name}.json").write_text(json.dumps(rows, indent=0))
    return truth
