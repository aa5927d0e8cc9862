"""`Kitti360Adapter`: one KITTI-360 sequence -> one drivepose scene (format v1).

- Rig frame = the IMU/GPS "pose" frame of `poses.txt`; the trajectory has one sample per converted frame.
- Sensors: `image_00`, `image_01` (rectified perspective cameras, pinhole K = P_rect[:3, :3], size S_rect) and
  `velodyne` (the reference sensor; points x, y, z, reflectance in the Velodyne frame).
  `T_rig_from_image_0k = camToPose[k] @ inv(R_rect_0k)`, `T_rig_from_velodyne = camToPose[0] @ inv(cam0_to_velo)`,
  so `T_world_from_image_00` reproduces `cam0_to_world.txt`.
- Frames: the *posed* frames (ids in poses.txt; the unposed ones in between are skipped) inside `--frames`.
  Every sensor of frame f gets one time, the Velodyne timestamp of f (the dataset poses all sensors of a frame
  with the same pose); each sensor's own recorded timestamps are kept in `kitti360/frames.npz`.
- Time: the Velodyne scans are raw (`VELODYNE_SPIN`: not motion-compensated, each point's time from its azimuth);
  the cameras are global-shutter and triggered when the Velodyne faces forward, so every time offset starts at 0.
- Boxes: `data_3d_bboxes/*/{seq}.xml`; dynamic = `timestamp != -1` (one box per frame, timed with the Velodyne
  timestamp of that frame), static boxes are valid over their annotation window.
- Fisheye cameras `image_02` / `image_03` (`--cameras all`, or by name): camera model `mei` from
  `calibration/image_0k.yaml` (K = [[gamma1, 0, u0], [0, gamma2, v0], [0, 0, 1]], distortion xi, k1, k2, p1, p2),
  images `data_2d_raw/{seq}/image_0k/data_rgb/`, `T_rig_from_image_0k = camToPose[k]` (no rectification). The
  devkit's `CameraFisheye.cam2image` leaves p1, p2 out; the scene keeps them, as calibrated (leaving them out
  moves pixels by up to 0.6 px with the real calibration).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from drivepose.config import config_to_dict
from drivepose.errors import DriveposeError
from drivepose.format.v1 import SceneWriter
from drivepose.geometry import se3
from drivepose.model import Boxes, PoseSet, Sensor, Trajectory
from drivepose.progress import Progress

from ..common import (
    DynamicObjects,
    check_files_exist,
    check_output,
    make_subsequences,
    read_scan,
    select_cameras,
    write_camera_frames,
    write_lidar_frames,
)
from . import files
from .config import Config

LIDAR = "velodyne"
# The raw scans are not motion-compensated: the devkit unwraps them (helpers/curlVelodyneData_impl.c) by the
# fraction s = atan2(y, x) / 2 pi of the motion to the previous frame, 0 facing forward (the frame's time, when the
# cameras are triggered) and -+1/2 behind: the HDL-64E turns clockwise seen from above, from behind, at 10 Hz.
VELODYNE_SPIN = {"motion_compensated": False, "spin_period_ns": 100_000_000, "spin_start_azimuth_rad": np.pi,
                 "spin_direction": -1}
SIDECAR = "kitti360/frames.npz"


def _boxes(records: list[files.BoxRecord], frame_ids: np.ndarray, frame_ns: np.ndarray,
           velodyne_ns: np.ndarray) -> tuple[Boxes, dict]:
    """Boxes in the converted frame range: dynamic ones at their frame's Velodyne time, static ones at the first and
    last converted frame of their annotation window."""
    lo, hi = int(frame_ids[0]), int(frame_ids[-1])
    t, ids, T, size, moving, category = [], [], [], [], [], []
    static = dynamic = 0

    def add(ts, rec, is_moving):
        t.append(int(ts))
        ids.append(rec.global_id)
        T.append(rec.T_world_from_box)
        size.append(rec.size)
        moving.append(is_moving)
        category.append(rec.name)

    for rec in records:
        if rec.timestamp == -1:
            start = rec.start_frame if rec.start_frame >= 0 else lo
            end = rec.end_frame if rec.end_frame >= 0 else hi
            inside = np.flatnonzero((frame_ids >= start) & (frame_ids <= end))
            if len(inside) == 0:
                continue
            for k in sorted({inside[0], inside[-1]}):
                add(frame_ns[k], rec, False)
            static += 1
        else:
            f = rec.timestamp
            if f < lo - 1 or f > hi + 1 or f >= len(velodyne_ns) or velodyne_ns[f] < 0:
                continue
            add(velodyne_ns[f], rec, True)
            dynamic += 1
    if not t:
        return Boxes.empty(), {"static": 0, "dynamic": 0}
    boxes = Boxes(np.asarray(t, np.int64), np.asarray(ids, np.int64), np.stack(T), np.stack(size),
                  np.asarray(moving, bool), np.asarray(category, dtype=str))
    return boxes, {"static_objects": static, "dynamic_boxes": dynamic,
                   "moving_instances": int(len(np.unique(boxes.instance_ids[boxes.moving])))}


class Kitti360Adapter:
    """KITTI-360: the rectified perspective cameras (the fisheyes on request) and the Velodyne, poses from
    data_poses (IMU/GPS rig)."""

    name = "kitti360"
    Config = Config

    def __init__(self, config: Config | None = None):
        self.config = config if config is not None else Config()

    def scenes(self, source: Path | None) -> list[str]:
        if source is None:
            raise DriveposeError("no KITTI-360 root given", "convert kitti360", files.ROOT_FIX)
        return files.list_sequences(Path(source))

    def convert(self, source: Path | None, scene: str | None, out: Path, progress: Progress) -> Path:
        """Read calibration, poses and boxes of the sequence's posed frames, check every file, write the scene."""
        c = self.config
        if source is None:
            raise DriveposeError("no KITTI-360 root given", "convert kitti360", files.ROOT_FIX)
        root = Path(source)
        sequence = files.resolve_sequence(scene, files.list_sequences(root), root)
        L = files.Layout(root, sequence)
        out = check_output(Path(out), c.overwrite)
        cameras = select_cameras(c.cameras, files.CAMERAS, files.PERSPECTIVE, None, "kitti360 --cameras")
        with progress.task("reading calibration and poses", total=None):
            calib = _Calibration(L, cameras, progress)
            frames = _Frames(c, L, cameras)
        _check_frame_files(L, cameras, frames.ids)
        original, sensors = _original_pose_set(sequence, L, calib, cameras, frames)
        boxes, box_info = _read_boxes(c, L, root, sequence, frames, progress)
        dynamic = DynamicObjects(boxes, c.dynamic_mask_margin_m)
        cross_check = self._cross_check(L, original, frames.ids, frames.ns) if "image_00" in cameras else None
        source_info = {"adapter": self.name, "root": str(root.resolve()), "scene": sequence,
                       "config": config_to_dict(c)}
        with SceneWriter(out, name=sequence, reference_sensor=LIDAR, overwrite=c.overwrite, source=source_info) as w:
            w.add_pose_set(original)
            stats = _write_frames(w, c, L, sensors, frames, original, dynamic, progress)
            if len(boxes):
                w.set_boxes(boxes)
            first = int(np.searchsorted(frames.ids, c.subsequence_first_frame))
            subs, sub_info = make_subsequences(c, "kitti360", original, frames.ns, progress, first_index=first)
            if subs:
                w.set_subsequences(subs)
            sidecar = w.dir / SIDECAR
            sidecar.parent.mkdir(parents=True, exist_ok=True)
            np.savez(sidecar, frame_ids=frames.ids, frame_timestamps_ns=frames.ns,
                     **{f"{k}.native_timestamps_ns": v for k, v in frames.native.items()})
            w.metadata["kitti360"] = _scene_metadata(c, sequence, cameras, calib, frames, box_info, sub_info,
                                                     cross_check, stats)
            # The Velodyne triggers the cameras and every sensor of a frame is timed at its stamp: no per-sensor offset
            # is left to find, so `pose.time_offsets` auto leaves time out (on, it trades a camera's dt against its
            # along-track translation: docs/experiments.md, "KITTI-360: synchronised").
            w.metadata["time_synchronised"] = True
        progress.log(f"kitti360: {sequence}, {len(frames.ids)} posed frames ({frames.unposed} unposed skipped), "
                     f"cameras {', '.join(cameras)}, {len(subs)} subsequences")
        return out

    @staticmethod
    def _cross_check(L: files.Layout, original: PoseSet, frame_ids: np.ndarray, frame_ns: np.ndarray):
        """Largest difference between the converted image_00 poses and the dataset's cam0_to_world.txt (same frames)."""
        if not L.cam0_to_world.is_file():
            return None
        try:
            ids, T = files.read_pose_file(L.cam0_to_world, 16)
        except DriveposeError as e:
            return {"error": e.one_line()}
        common, ia, ib = np.intersect1d(frame_ids, ids, return_indices=True)
        if not len(common):
            return {"frames": 0}
        ours = original.T_world_from_sensor("image_00", frame_ns[ia])
        rot, trans = se3.relative_error(ours, T[ib])
        return {"frames": int(len(common)), "max_rotation_deg": float(rot.max()),
                "max_translation_m": float(trans.max())}

    # --- export --------------------------------------------------------------------------------------------------
    def export(self, scene, pose_set: PoseSet, out: Path, progress: Progress) -> Path:
        """Write `pose_set` as KITTI-360 files under `out`: data_poses/{seq}/poses.txt and cam0_to_world.txt,
        calibration/calib_cam_to_pose.txt and calib_cam_to_velo.txt (see docs/adapters.md)."""
        from .export import export_pose_set

        return export_pose_set(scene, pose_set, Path(out), progress)


# --- the steps of convert ----------------------------------------------------------------------------------------
class _Calibration:
    """calibration/: camera -> pose, camera 0 -> Velodyne, the rectified perspective cameras and the fisheye
    (MEI) parameters (required for the converted fisheyes, kept in the metadata for all)."""

    def __init__(self, L: files.Layout, cameras: list[str], progress: Progress):
        self.cam_to_pose = files.read_cam_to_pose(L.cam_to_pose)
        for cam in {"image_00", *cameras}:
            if cam not in self.cam_to_pose:
                raise DriveposeError(f"no {cam}: line", str(L.cam_to_pose), "restore the calibration file")
        self.T_velo_from_cam0 = files.read_cam_to_velo(L.cam_to_velo)
        perspective = files.read_perspective(L.perspective)
        self.rect = {cam: files.rectified_camera(perspective, cam, L.perspective) for cam in cameras
                     if cam in files.PERSPECTIVE}
        self.R_rect_all = {}  # both perspective cameras' R_rect when present, for exports
        for cam in files.PERSPECTIVE:
            try:
                self.R_rect_all[cam] = files.rectified_camera(perspective, cam, L.perspective).R_rect[:3, :3].tolist()
            except DriveposeError:
                pass
        self.fisheye = {}
        for cam in files.FISHEYE:
            if L.fisheye_yaml(cam).exists():
                try:
                    self.fisheye[cam] = files.read_fisheye_yaml(L.fisheye_yaml(cam))
                except DriveposeError as e:
                    if cam in cameras:
                        raise
                    self.fisheye[cam] = {"error": e.one_line()}  # not converted: report, don't fail
                    progress.log(f"warning: {e.one_line()}")
            elif cam in cameras:
                raise DriveposeError(f"no fisheye calibration for camera {cam}", str(L.fisheye_yaml(cam)),
                                     "restore the calibration file, or leave the camera out of --cameras")
        for cam in cameras:
            if cam in files.FISHEYE and self.fisheye[cam]["model_type"] != "MEI":
                raise DriveposeError(f"camera {cam} has model_type {self.fisheye[cam]['model_type']!r}; only MEI "
                                     "is read", str(L.fisheye_yaml(cam)), "restore the calibration file")

    def sensor(self, cam: str) -> tuple[Sensor, np.ndarray]:
        """The camera's model and T_rig_from_camera: rectified pinhole, or MEI for a fisheye."""
        if cam in files.FISHEYE:
            m = self.fisheye[cam]
            K = np.array([[m["gamma1"], 0.0, m["u0"]], [0.0, m["gamma2"], m["v0"]], [0.0, 0.0, 1.0]])
            distortion = {k: m[k] for k in ("xi", "k1", "k2", "p1", "p2")}
            sensor = Sensor(cam, "camera", m["image_width"], m["image_height"], K, "mei", distortion)
            return sensor, se3.orthonormalize(self.cam_to_pose[cam])
        rect = self.rect[cam]
        sensor = Sensor(cam, "camera", rect.width, rect.height, rect.K, "pinhole")
        return sensor, se3.orthonormalize(self.cam_to_pose[cam] @ se3.inverse(rect.R_rect))


class _Frames:
    """The posed frames inside `frames`: ids, rig poses, their Velodyne times, and each sensor's own times."""

    def __init__(self, c: Config, L: files.Layout, cameras: list[str]):
        all_ids, all_T = files.read_pose_file(L.poses, 12)
        start, end = c.frame_range()
        keep = (all_ids >= start) & ((all_ids < end) if end is not None else True)
        if not keep.any():
            raise DriveposeError(f"no posed frame in --frames {c.frames} (posed frames: {all_ids[0]}.."
                                 f"{all_ids[-1]}, {len(all_ids)} of them)", str(L.poses),
                                 "choose a range that contains posed frames")
        self.ids, self.T_world_from_rig = all_ids[keep], all_T[keep]
        span = np.arange(self.ids[0], self.ids[-1] + 1)
        self.unposed = int(len(np.setdiff1d(span, self.ids)))
        self.velodyne_ns = files.read_timestamps(L.velodyne_timestamps)
        self.ns = files.timestamps_of(self.velodyne_ns, self.ids, L.velodyne_timestamps)
        self.native = {"velodyne": self.ns}
        for cam in cameras:
            if L.image_timestamps(cam).is_file():
                cam_ns = files.read_timestamps(L.image_timestamps(cam))
                pad = np.full(max(0, int(self.ids[-1]) + 1 - len(cam_ns)), -1, np.int64)
                self.native[cam] = np.concatenate([cam_ns, pad])[self.ids]


def _check_frame_files(L: files.Layout, cameras: list[str], frame_ids: np.ndarray) -> None:
    """Every file of every frame exists before anything is written."""
    fix = "restore the file, or restrict the frames with --frames START:END"
    check_files_exist([L.velodyne(f) for f in frame_ids], "Velodyne scans of posed frames", fix)
    for cam in cameras:
        check_files_exist([L.image(cam, f) for f in frame_ids], f"{cam} images of posed frames", fix)


def _original_pose_set(sequence: str, L: files.Layout, calib: _Calibration, cameras: list[str],
                       frames: _Frames) -> tuple[PoseSet, dict[str, Sensor]]:
    """The dataset's poses (poses.txt, extrinsics from calibration/) and the cameras' models."""
    T_rig_from_cam0 = calib.cam_to_pose["image_00"]
    extrinsics = {LIDAR: T_rig_from_cam0 @ se3.inverse(calib.T_velo_from_cam0)}
    sensors = {}
    for cam in cameras:
        sensors[cam], extrinsics[cam] = calib.sensor(cam)
    original = PoseSet("original", LIDAR, extrinsics,
                       Trajectory(frames.ns, frames.T_world_from_rig, f"{L.poses}"),
                       metadata={"source": f"KITTI-360 {sequence}: data_poses poses.txt (IMU/GPS -> world) "
                                           "and calibration/", "rig_frame": "KITTI-360 IMU/GPS 'pose' frame"})
    return original, sensors


def _read_boxes(c: Config, L: files.Layout, root: Path, sequence: str, frames: _Frames,
                progress: Progress) -> tuple[Boxes, dict]:
    """The sequence's 3D boxes in the converted frames (none, with a message, without a bboxes file)."""
    box_path = L.bboxes(c.boxes)
    if box_path is None:
        progress.log(f"kitti360: no 3D boxes for {sequence}: no dynamic masks, no point removal")
        return Boxes.empty(), {"file": None}
    boxes, counts = _boxes(files.read_bboxes(box_path), frames.ids, frames.ns, frames.velodyne_ns)
    return boxes, {"file": str(box_path.relative_to(root)), **counts}


def _write_frames(w: SceneWriter, c: Config, L: files.Layout, sensors: dict[str, Sensor], frames: _Frames,
                  original: PoseSet, dynamic: DynamicObjects, progress: Progress) -> dict:
    """Write every camera's images and masks, then the Velodyne scans; the per-sensor statistics."""
    stats = {}
    for cam in sensors:
        stats[cam] = write_camera_frames(
            w, sensors[cam], frames.ns, [L.image(cam, f) for f in frames.ids],
            original.T_world_from_sensor(cam, frames.ns), c, dynamic, progress, f"{cam} image")
    lidar = Sensor(LIDAR, "lidar", point_columns=("x", "y", "z", "reflectance"), **VELODYNE_SPIN)
    stats[LIDAR] = write_lidar_frames(
        w, lidar, frames.ns, [L.velodyne(f) for f in frames.ids], lambda p: read_scan(p, 4, "Velodyne scan"),
        original.T_world_from_sensor(LIDAR, frames.ns), c, dynamic, progress)
    return stats


def _scene_metadata(c: Config, sequence: str, cameras: list[str], calib: _Calibration, frames: _Frames,
                    box_info: dict, sub_info: dict, cross_check: dict | None, stats: dict) -> dict:
    """The scene's `kitti360` metadata: frames, the dataset's calibration, boxes and the cam0_to_world check."""
    return {
        "sequence": sequence,
        "rig_frame": "IMU/GPS 'pose' frame of data_poses/{seq}/poses.txt",
        "frames": {"first_id": int(frames.ids[0]), "last_id": int(frames.ids[-1]), "count": len(frames.ids),
                   "unposed_skipped": frames.unposed, "ids_file": SIDECAR,
                   "clock": "all sensors of frame f at the Velodyne timestamp of f"},
        "calibration": {
            "calib_cam_to_pose": {k: v[:3].tolist() for k, v in calib.cam_to_pose.items()},
            "calib_cam_to_velo": calib.T_velo_from_cam0[:3].tolist(),
            "R_rect": calib.R_rect_all,
            "P_rect": {cam: calib.rect[cam].P.tolist() for cam in cameras if cam in calib.rect},
            "fisheye_mei": calib.fisheye,
        },
        "boxes": box_info,
        "subsequences": {**sub_info, "first_frame_id": int(c.subsequence_first_frame)},
        "cam0_to_world_check": cross_check,
        "conversion": stats,
    }
