"""A tiny KITTI-360 root in the dataset's real layout and encodings, from a known rig and trajectory.

Built from the on-disk specification (shared/datasets.md, section 1), with its pitfalls:
- pose gaps: files for frames 0..8, `poses.txt` only for 2, 3, 4, 6, 7, 8 (frame 5 and 0, 1 have no pose);
- the R_rect chain: `calib_cam_to_pose` holds the *unrectified* cameras; the rectified camera k is
  `camToPose[k] @ inv(R_rect_0k)` (R_rect_00, R_rect_01 are real rotations, P_rect_01 has the baseline term);
- `perspective.txt` in KITTI-raw style with the non-numeric `calib_time:` line and unused keys;
- fisheye `image_02.yaml` / `image_03.yaml` in OpenCV-FileStorage YAML starting with `%YAML:1.0`;
- timestamps `YYYY-MM-DD HH:MM:SS.fffffffff`, images 16x8 PNG, Velodyne scans float32 (N, 4);
- `data_3d_bboxes/train/{seq}.xml`: opencv-matrix transforms (rotation x scale, unit-cube vertices), one dynamic car
  with a box per frame (timestamp = frame id, also at the unposed frame 5), a static parked car and a building.

```python
truth = make_kitti360(tmp_path / "KITTI-360")
truth.T_world_from_sensor("image_00", frame=3)    # the known pose
```
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image
from scipy.spatial.transform import Rotation

SEQ = "2013_05_28_drive_0000_sync"
FRAMES_ON_DISK = tuple(range(9))
POSED = (2, 3, 4, 6, 7, 8)
W, H = 16, 8
# image_02.yaml's MEI parameters, for a 1400x1400 image shrunk 25 times (56x56; xi and the distortion unchanged)
FISHEYE_SIZE = 56
MEI = {"xi": 2.2134047507854890, "k1": 1.6798235660113681e-02, "k2": 1.6548773243373522, "p1": 4.2223943394772046e-04,
       "p2": 4.2462134260997584e-04, "gamma1": 1336.3220825849971 / 25, "gamma2": 1335.7883350012958 / 25,
       "u0": (716.94323510126321 + 0.5) / 25 - 0.5, "v0": (705.76498308221585 + 0.5) / 25 - 0.5}
FX = 10.0
BASELINE = 0.6
T0_NS = 1369730762_917633536  # 2013-05-28 08:46:02.917633536 UTC
DT_NS = 103_612_345
POINTS_PER_SCAN = 20
CAR_SIZE = np.array([4.2, 1.8, 1.5])  # extents along box x (length), y, z
CAR_INSTANCE = 1
KITTI_ID_CAR = 13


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


def format_timestamp(ns: int) -> str:
    s, frac = divmod(int(ns), 1_000_000_000)
    return time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(s)) + f".{frac:09d}"


@dataclass
class Kitti360Truth:
    root: Path
    sequence: str
    posed: tuple[int, ...]
    velodyne_ns: dict[int, int]
    camera_ns: dict[str, dict[int, int]]
    T_world_from_rig: dict[int, np.ndarray]
    cam_to_pose: dict[str, np.ndarray]  # unrectified camera -> rig (IMU/GPS)
    R_rect: dict[str, np.ndarray]  # 4x4, unrectified -> rectified
    K: dict[str, np.ndarray]
    P_rect: dict[str, np.ndarray]
    T_velo_from_cam0: np.ndarray
    car_boxes: dict[int, np.ndarray] = field(default_factory=dict)  # frame -> T_world_from_box (centre)
    static_box: np.ndarray | None = None
    static_points_world: dict[int, np.ndarray] = field(default_factory=dict)
    car_points_world: dict[int, np.ndarray] = field(default_factory=dict)
    scans: dict[int, np.ndarray] = field(default_factory=dict)  # as written (velodyne frame, float32)
    images: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)

    @property
    def T_rig_from_velodyne(self) -> np.ndarray:
        return self.cam_to_pose["image_00"] @ _inv(self.T_velo_from_cam0)

    def T_rig_from_sensor(self, sensor: str) -> np.ndarray:
        if sensor == "velodyne":
            return self.T_rig_from_velodyne
        return self.cam_to_pose[sensor] @ _inv(self.R_rect[sensor])

    def T_world_from_sensor(self, sensor: str, frame: int) -> np.ndarray:
        return self.T_world_from_rig[frame] @ self.T_rig_from_sensor(sensor)

    def path(self, *parts: str) -> Path:
        return self.root.joinpath(*parts)

    def scan_path(self, frame: int) -> Path:
        return self.root / "data_3d_raw" / self.sequence / "velodyne_points" / "data" / f"{frame:010d}.bin"

    def image_path(self, camera: str, frame: int) -> Path:
        return self.root / "data_2d_raw" / self.sequence / camera / "data_rect" / f"{frame:010d}.png"


def _num(x: float, precision: str) -> str:
    return repr(float(x)) if precision == "repr" else f"{x:e}"


def _nums(a, precision: str) -> str:
    return " ".join(_num(v, precision) for v in np.asarray(a, dtype=np.float64).ravel())


def _opencv_matrix(tag: str, a: np.ndarray, dt: str = "d") -> str:
    a = np.asarray(a)
    data = " ".join(str(int(v)) if dt == "u" else repr(float(v)) for v in a.ravel())
    return (f"<{tag} type_id=\"opencv-matrix\">\n<rows>{a.shape[0]}</rows>\n<cols>{a.shape[1]}</cols>\n<dt>{dt}</dt>\n"
            f"<data>{data}</data></{tag}>")


UNIT_CUBE = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
CUBE_FACES = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],
                       [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])


def _xml_object(k: int, kitti_id: int, instance: int, timestamp: int, T_world_from_box: np.ndarray, size,
                label: str, start: int = 0, end: int = 8) -> str:
    transform = T_world_from_box.copy()
    transform[:3, :3] = T_world_from_box[:3, :3] @ np.diag(size)  # rotation x scale, as the dataset stores it
    return (f"<object{k}>\n<label>{label}</label>\n<semanticId>{kitti_id}</semanticId>\n"
            f"<instanceId>{instance}</instanceId>\n<category>{label}</category>\n<level>0</level>\n"
            f"<index>{k}</index>\n<start_frame>{start}</start_frame>\n<end_frame>{end}</end_frame>\n"
            f"<timestamp>{timestamp}</timestamp>\n"
            + _opencv_matrix("transform", transform) + "\n" + _opencv_matrix("vertices", UNIT_CUBE) + "\n"
            + _opencv_matrix("faces", CUBE_FACES, "u") + f"\n</object{k}>\n")


def make_kitti360(root: Path, precision: str = "repr", seed: int = 0, sequence: str = SEQ) -> Kitti360Truth:
    """Write the fixture under `root` (the KITTI-360 root) and return the known values.

    `precision="repr"` writes every number exactly; `"kitti"` writes `%e` (6 decimals) like the real files, so
    rotations are only orthonormal to ~1e-6.
    """
    rng = np.random.default_rng(seed)
    root = Path(root)
    # --- rig: IMU/GPS frame x forward, y left, z up; cameras OpenCV
    R_rig_cam = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    R_cam0 = _rot(0.010, -0.020, 0.015) @ R_rig_cam
    R_cam1 = _rot(-0.008, -0.012, 0.020) @ R_rig_cam
    cam_to_pose = {
        "image_00": _T(R_cam0, [1.55, 0.30, 0.72]),
        "image_01": _T(R_cam1, [1.56, 0.30 - BASELINE, 0.73]),
        "image_02": _T(_rot(1.50, 0.3, 0.0) @ R_rig_cam, [0.80, 0.95, 0.90]),  # fisheyes look sideways
        "image_03": _T(_rot(-1.50, 0.3, 0.0) @ R_rig_cam, [0.80, -0.95, 0.90]),
    }
    R_rectified = _rot(0.004, -0.016, 0.018) @ R_rig_cam  # the common orientation of both rectified cameras
    R_rect = {cam: _T(R_rectified.T @ cam_to_pose[cam][:3, :3], [0, 0, 0]) for cam in ("image_00", "image_01")}
    K = np.array([[FX, 0.0, 7.5], [0.0, FX, 3.5], [0.0, 0.0, 1.0]])
    P_rect = {"image_00": np.c_[K, [0.0, 0.0, 0.0]], "image_01": np.c_[K, [-FX * BASELINE, 0.0, 0.0]]}
    # velodyne 0.3 m behind and 0.35 m above image_00 (in the rig frame), axes x fwd, y left, z up
    R_rig_velo = _rot(0.015, 0.01, -0.008)
    T_rig_velo = _T(R_rig_velo, [1.25, 0.28, 1.07])
    T_velo_from_cam0 = _inv(T_rig_velo) @ cam_to_pose["image_00"]

    # --- trajectory and clocks
    velodyne_ns = {f: T0_NS + f * DT_NS + int(rng.integers(-2000, 2000)) for f in FRAMES_ON_DISK}
    camera_ns = {"image_00": {f: t + 812_345 for f, t in velodyne_ns.items()},
                 "image_01": {f: t + 905_432 for f, t in velodyne_ns.items()}}
    origin = np.array([845.123, 3723.456, 116.789])
    yaw0 = 0.6

    def rig_pose(t_ns: int) -> np.ndarray:
        s = (t_ns - T0_NS) * 1e-9
        yaw, pitch, roll = yaw0 + 0.05 * s, 0.01 + 0.02 * s, -0.01 * s
        p = origin + _rot(yaw0) @ np.array([5.0 * s, 0.1 * s * s, 0.05 * s])
        return _T(_rot(yaw, pitch, roll), p)

    T_world_from_rig = {f: rig_pose(velodyne_ns[f]) for f in POSED}

    def car_pose(t_ns: int) -> np.ndarray:  # drives ahead in the same lane, slower than the ego vehicle
        s = (t_ns - velodyne_ns[2]) * 1e-9
        ground_z = origin[2] - 1.0
        p = origin + _rot(yaw0) @ np.array([10.5 + 4.0 * s, 0.0, 0.0])
        return _T(_rot(yaw0), [p[0], p[1], ground_z + CAR_SIZE[2] / 2])

    truth = Kitti360Truth(root, sequence, POSED, velodyne_ns, camera_ns, T_world_from_rig, cam_to_pose, R_rect,
                          {c: K.copy() for c in ("image_00", "image_01")}, P_rect, T_velo_from_cam0)
    boxed_frames = range(2, 9)
    truth.car_boxes = {f: car_pose(velodyne_ns[f]) for f in boxed_frames}
    truth.static_box = _T(_rot(yaw0 + 0.05), origin + _rot(yaw0) @ np.array([14.0, -4.5, -1.0 + 0.75]))

    # --- calibration/
    cal = root / "calibration"
    cal.mkdir(parents=True, exist_ok=True)
    (cal / "calib_cam_to_pose.txt").write_text(
        "".join(f"{cam}: {_nums(T[:3], precision)}\n" for cam, T in cam_to_pose.items()))
    (cal / "calib_cam_to_velo.txt").write_text(_nums(T_velo_from_cam0[:3], precision) + "\n")
    lines = ["calib_time: 09-Jan-2012 13:57:47", "corner_dist: 9.950000e-02"]
    for k, cam in enumerate(("image_00", "image_01")):
        lines += [f"S_{k:02d}: 1.392000e+03 5.120000e+02", f"K_{k:02d}: " + _nums(K * 1.02, "kitti"),
                  f"D_{k:02d}: -3.691481e-01 1.968681e-01 1.353473e-03 5.677587e-04 -6.770705e-02",
                  f"R_{k:02d}: " + _nums(np.eye(3), "kitti"), f"T_{k:02d}: 0.000000e+00 0.000000e+00 0.000000e+00",
                  f"S_rect_{k:02d}: {float(W):e} {float(H):e}",
                  f"R_rect_{k:02d}: " + _nums(R_rect[cam][:3, :3], precision),
                  f"P_rect_{k:02d}: " + _nums(P_rect[cam], precision)]
    (cal / "perspective.txt").write_text("\n".join(lines) + "\n")
    (cal / "calib_sick_to_velo.txt").write_text(_nums(np.eye(4)[:3], "kitti") + "\n")
    for cam, w in (("image_02", f"image_width:{FISHEYE_SIZE}"), ("image_03", f"image_width: {FISHEYE_SIZE}")):
        m = MEI
        (cal / f"{cam}.yaml").write_text(
            "%YAML:1.0\n---\nmodel_type: MEI\ncamera_name: " + cam + "\n" + w + f"\nimage_height: {FISHEYE_SIZE}\n"
            f"mirror_parameters:\n   xi: {m['xi']:.16e}\ndistortion_parameters:\n"
            f"   k1: {m['k1']:.16e}\n   k2: {m['k2']:.16e}\n   p1: {m['p1']:.16e}\n"
            f"   p2: {m['p2']:.16e}\nprojection_parameters:\n   gamma1: {m['gamma1']:.16e}\n"
            f"   gamma2: {m['gamma2']:.16e}\n   u0: {m['u0']:.16e}\n   v0: {m['v0']:.16e}\n")

    # --- data_poses/
    poses_dir = root / "data_poses" / sequence
    poses_dir.mkdir(parents=True, exist_ok=True)
    (poses_dir / "poses.txt").write_text(
        "".join(f"{f} {_nums(T_world_from_rig[f][:3], precision)}\n" for f in POSED))
    (poses_dir / "cam0_to_world.txt").write_text(
        "".join(f"{f} {_nums(truth.T_world_from_sensor('image_00', f), precision)}\n" for f in POSED))

    # --- data_2d_raw/ (perspective + two fisheye frames), timestamps
    for cam in ("image_00", "image_01"):
        d = root / "data_2d_raw" / sequence / cam / "data_rect"
        d.mkdir(parents=True, exist_ok=True)
        for f in FRAMES_ON_DISK:
            v, u = np.mgrid[0:H, 0:W]
            img = np.stack([(u * 16 + f * 7) % 256, (v * 32 + 3 * f) % 256,
                            np.full_like(u, 60 if cam == "image_00" else 180)], -1).astype(np.uint8)
            truth.images[(cam, f)] = img
            Image.fromarray(img).save(d / f"{f:010d}.png")
        (d.parent / "timestamps.txt").write_text(
            "".join(format_timestamp(camera_ns[cam][f]) + "\n" for f in FRAMES_ON_DISK))
    for cam in ("image_02", "image_03"):
        d = root / "data_2d_raw" / sequence / cam / "data_rgb"
        d.mkdir(parents=True, exist_ok=True)
        for f in FRAMES_ON_DISK:
            v, u = np.mgrid[0:FISHEYE_SIZE, 0:FISHEYE_SIZE]
            img = np.stack([(u * 4 + f * 7) % 256, (v * 4 + 3 * f) % 256,
                            np.full_like(u, 90 if cam == "image_02" else 200)], -1).astype(np.uint8)
            truth.images[(cam, f)] = img
            Image.fromarray(img).save(d / f"{f:010d}.png")
        (d.parent / "timestamps.txt").write_text(
            "".join(format_timestamp(velodyne_ns[f] + 500_000) + "\n" for f in FRAMES_ON_DISK))

    # --- data_3d_raw/: static points (away from the car) + points on the car
    vdir = root / "data_3d_raw" / sequence / "velodyne_points" / "data"
    vdir.mkdir(parents=True, exist_ok=True)
    (vdir.parent / "timestamps.txt").write_text(
        "".join(format_timestamp(velodyne_ns[f]) + "\n" for f in FRAMES_ON_DISK))
    n_car = 6
    for f in FRAMES_ON_DISK:
        T_rig = T_world_from_rig.get(f, rig_pose(velodyne_ns[f]))  # unposed frames still have a scan
        T_world_velo = T_rig @ T_rig_velo
        static = []
        while len(static) < POINTS_PER_SCAN - n_car:
            p_rig = rng.uniform([-15, -15, -1.0], [25, 15, 4.0])
            p = (T_rig[:3, :3] @ p_rig + T_rig[:3, 3])
            far = all(np.all(np.abs(_inv(B)[:3, :3] @ p + _inv(B)[:3, 3]) > CAR_SIZE / 2 + 1.5)
                      for B in list(truth.car_boxes.values()) + [car_pose(velodyne_ns[f])])
            if far:
                static.append(p)
        B = car_pose(velodyne_ns[f])
        local = rng.uniform(-0.4, 0.4, (n_car, 3)) * CAR_SIZE
        car = local @ B[:3, :3].T + B[:3, 3]
        world = np.concatenate([np.asarray(static), car])
        order = rng.permutation(len(world))
        world = world[order]
        is_car = order >= len(static)
        velo = world @ _inv(T_world_velo)[:3, :3].T + _inv(T_world_velo)[:3, 3]
        scan = np.c_[velo, rng.uniform(0, 1, len(velo))].astype("<f4")
        scan.tofile(vdir / f"{f:010d}.bin")
        truth.scans[f] = scan
        truth.static_points_world[f] = world[~is_car]
        truth.car_points_world[f] = world[is_car]

    # --- data_3d_bboxes/train/{seq}.xml
    objs = [_xml_object(0, 11, 5, -1, _T(_rot(yaw0), origin + _rot(yaw0) @ np.array([30.0, 12.0, 4.0])),
                        [10.0, 8.0, 9.0], "building"),
            _xml_object(1, KITTI_ID_CAR, 2, -1, truth.static_box, CAR_SIZE, "car")]
    for k, f in enumerate(boxed_frames, start=2):
        objs.append(_xml_object(k, KITTI_ID_CAR, CAR_INSTANCE, f, truth.car_boxes[f], CAR_SIZE, "car"))
    bdir = root / "data_3d_bboxes" / "train"
    bdir.mkdir(parents=True, exist_ok=True)
    (bdir / f"{sequence}.xml").write_text('<?xml version="1.0"?>\n<opencv_storage>\n' + "".join(objs)
                                          + "</opencv_storage>\n")
    return truth
