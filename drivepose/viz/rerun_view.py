"""A Rerun recording (`.rrd`) of a scene under several pose sets (rerun-sdk, `pip install 'drivepose[view]'`),
written by `drivepose view`, for scrubbing through the drive in the Rerun viewer (`rerun FILE.rrd`).

```
info                              scene, pose sets, the world origin subtracted (a text document)
world                             the scene's world frame, z up, minus `origin` (float32 in the viewer)
world/<pose set>/trajectory       the rig trajectory (line strip)
world/<pose set>/<lidar>          each scan, posed at its time by the pose set (points, one colour per pose set)
world/<pose set>/<camera>         the camera pose at each image time (Transform3D)
world/<pose set>/<camera>/image   the camera's pinhole frustum (Pinhole), the image, and its dynamic mask (`mask`);
                                  a `mei` fisheye has no frustum (no pinhole describes it): its image is in 2D only
world/boxes                       the annotated boxes around each scan time (moving orange, static grey)
```
Every pose set has its own subtree, so each can be shown or hidden. One timeline, `sensor_time` (the sensor
timestamps), holds every frame. Frames are read one at a time and streamed to the file, so memory stays bounded
whatever the drive's length; `every`, `max_frames`, `image_downscale` and `max_points` bound the file's size.
The viewer's pinhole has no distortion: images of distorted lenses are drawn as if undistorted, points and poses are
exact. Fisheyes (`mei`, which see past 90°) get no Pinhole, so the viewer shows their images in 2D views and their
poses as axes, not in the 3D view; `info` lists them. A pose set logs nothing at the frames outside its time span
(an optimizer's output may cover only its subsequences): the viewer keeps showing its last pose there. The file is
written to a temporary sibling and renamed into place when complete.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from ..errors import DriveposeError, MissingDependencyError
from ..geometry import se3
from .project import covers

TIMELINE = "sensor_time"
INSTALL_HINT = "pip install 'drivepose[view]' (or pip install rerun-sdk)"
PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (23, 190, 207)]
MOVING_RGB, STATIC_RGB = (255, 140, 0), (150, 150, 150)
MASK_RGBA = (255, 0, 255, 110)
ORIGIN_ROUNDING_M = 10.0


@dataclass(frozen=True)
class ViewOptions:
    every: int = 1  # keep every N-th frame of each sensor
    max_frames: int | None = None  # at most this many frames per sensor (after `every`)
    image_downscale: int = 2  # images averaged over f x f blocks (1: full size)
    max_points: int | None = 50_000  # at most this many points per scan (a fixed random subset); None: all
    images: bool = True  # log the camera images (frusta and poses are logged either way)
    subsequence: str | None = None  # only frames inside this subsequence
    jpeg_quality: int = 85


def require_rerun() -> Any:
    """Import and return `rerun`, or raise `MissingDependencyError` naming the extra to install."""
    try:
        import rerun
    except ModuleNotFoundError:
        raise MissingDependencyError("drivepose view needs rerun-sdk, which is not installed", "drivepose view",
                                     INSTALL_HINT) from None
    return rerun


def _check(options: ViewOptions) -> None:
    if options.every < 1:
        raise DriveposeError(f"--every {options.every} keeps no frame", "--every", "give an integer >= 1")
    if options.max_frames is not None and options.max_frames < 1:
        raise DriveposeError(f"--max-frames {options.max_frames} keeps no frame", "--max-frames",
                             "give an integer >= 1")
    if options.image_downscale < 1:
        raise DriveposeError(f"--image-downscale {options.image_downscale} is not a factor", "--image-downscale",
                             "give an integer >= 1")
    if options.max_points is not None and options.max_points < 1:
        raise DriveposeError(f"--max-points {options.max_points} keeps no point", "--max-points",
                             "give an integer >= 1")


def selected_frames(scene: Any, sensor: str, options: ViewOptions) -> np.ndarray:
    """Indices of the frames of `sensor` to log: inside the subsequence, every `every`-th, at most `max_frames`."""
    t = scene.frames(sensor).timestamps_ns
    keep = np.ones(len(t), bool)
    if options.subsequence is not None:
        keep &= scene.subsequence(options.subsequence).contains(t)
    idx = np.flatnonzero(keep)[:: options.every]
    return idx if options.max_frames is None else idx[: options.max_frames]


def frame_events(scene: Any, sensors: Sequence[str], options: ViewOptions) -> list[tuple[int, str, int]]:
    """(timestamp ns, sensor, frame index) of every frame to log, in time order (three integers per frame)."""
    events = []
    for s in sensors:
        t = scene.frames(s).timestamps_ns
        events += [(int(t[i]), s, int(i)) for i in selected_frames(scene, s, options)]
    return sorted(events)


def world_origin(scene: Any, pose_set: Any) -> np.ndarray:
    """The first rig position of `pose_set`, rounded to `ORIGIN_ROUNDING_M`: subtracted from every position so the
    viewer's float32 keeps centimetres in a dataset's UTM-sized world frame."""
    return np.round(pose_set.trajectory.positions[0] / ORIGIN_ROUNDING_M) * ORIGIN_ROUNDING_M


def rerun_pinhole_K(K: np.ndarray) -> np.ndarray:
    """OpenCV intrinsics (pixel centres at integers) as Rerun's (pixel centres at +0.5)."""
    K = np.array(K, dtype=np.float64)
    K[0, 2] += 0.5
    K[1, 2] += 0.5
    return K


def write_recording(scene: Any, pose_sets: Sequence[str], out: Path, progress: Any,
                    options: ViewOptions = ViewOptions()) -> dict[str, Any]:
    """Write the recording of `scene` under `pose_sets` to `out` (atomically); returns a JSON-ready summary."""
    rr = require_rerun()
    _check(options)
    from ..atomic import atomic_path

    loaded = [scene.pose_set(name) for name in pose_sets]
    if not loaded:
        raise DriveposeError("no pose set to show", "--poses", "name at least one pose set")
    origin = world_origin(scene, loaded[0])
    sensors = [*scene.lidars(), *scene.cameras()]
    events = frame_events(scene, sensors, options)
    out = Path(out)
    writer = _Writer(rr, scene, loaded, origin, options)
    with atomic_path(out) as tmp:
        writer.rec.save(tmp)
        try:
            writer.log_static()
            with progress.task("view: recording", total=len(events)) as task:
                for t, sensor, i in events:
                    writer.log_frame(t, sensor, i)
                    task.advance(1)
        finally:
            writer.close()  # the file is complete before it is renamed, and closed before an error removes it
    counts = {s: 0 for s in sensors}
    for _, s, _ in events:
        counts[s] += 1
    return {"scene": str(scene.path), "file": str(out), "bytes": out.stat().st_size, "pose_sets": list(pose_sets),
            "timeline": TIMELINE, "origin": origin.tolist(), "frames": counts, "entities": sorted(writer.entities)}


class _Writer:
    """Logs one scene into one recording stream; `entities` collects the entity paths it logged."""

    def __init__(self, rr: Any, scene: Any, pose_sets: Sequence[Any], origin: np.ndarray, options: ViewOptions):
        self.rr, self.scene, self.pose_sets, self.origin, self.options = rr, scene, pose_sets, origin, options
        self.rec = rr.RecordingStream("drivepose")
        self.boxes = scene.boxes()
        self.entities: set[str] = set()
        self.colors = {ps.name: PALETTE[k % len(PALETTE)] for k, ps in enumerate(pose_sets)}

    def _log(self, path: str, archetype: Any, static: bool = False) -> None:
        self.rec.log(path, archetype, static=static)
        self.entities.add(path)

    def _local(self, points_world: np.ndarray) -> np.ndarray:
        return (np.asarray(points_world, dtype=np.float64) - self.origin).astype(np.float32)

    def log_static(self) -> None:
        rr = self.rr
        text = (f"scene {self.scene.name} ({self.scene.path})\npose sets: {', '.join(self.colors)}\n"
                f"world origin subtracted: {self.origin.tolist()} m\ntimeline: {TIMELINE}")
        fisheyes = [c for c in self.scene.cameras() if not self._camera(c).has_unit_z_rays]
        if fisheyes:
            text += (f"\nfisheyes without a frustum (mei: no pinhole describes them; images in 2D views only): "
                     f"{', '.join(fisheyes)}")
        self._log("info", rr.TextDocument(text), static=True)
        self._log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for ps in self.pose_sets:
            strip = self._local(ps.trajectory.positions)
            self._log(f"world/{ps.name}/trajectory", rr.LineStrips3D([strip], colors=[self.colors[ps.name]],
                                                                      radii=rr.Radius.ui_points(1.5)), static=True)
            for camera in self.scene.cameras():
                if self._camera(camera).has_unit_z_rays:
                    self._log(f"world/{ps.name}/{camera}/image", self._pinhole(camera), static=True)
                frames = self.scene.frames(camera)
                if len(frames) and frames[0].mask_path is not None:
                    self._log(f"world/{ps.name}/{camera}/image/mask",
                              rr.AnnotationContext([(1, "dynamic", MASK_RGBA)]), static=True)

    def _camera(self, camera: str):
        return self.scene.sensors[camera].camera.downscaled(self.options.image_downscale)

    def _pinhole(self, camera: str) -> Any:
        model = self._camera(camera)
        return self.rr.Pinhole(image_from_camera=rerun_pinhole_K(model.K), width=model.width, height=model.height,
                               camera_xyz=self.rr.ViewCoordinates.RDF, image_plane_distance=1.0)

    def log_frame(self, t: int, sensor: str, i: int) -> None:
        self.rec.set_time(TIMELINE, timestamp=np.datetime64(int(t), "ns"))
        if self.scene.sensors[sensor].kind == "lidar":
            self._log_scan(t, sensor, i)
        else:
            self._log_image(t, sensor, i)

    def _posed(self, sensor: str, t: int) -> Iterator[tuple[Any, np.ndarray]]:
        """(pose set, T_world_from_sensor) of the pose sets that cover time `t`."""
        for ps in self.pose_sets:
            if covers(ps, sensor, t):
                yield ps, ps.T_world_from_sensor(sensor, t)[0]

    def _log_scan(self, t: int, lidar: str, i: int) -> None:
        rr = self.rr
        points = self.scene.load_points(lidar, i)[:, :3].astype(np.float64)
        if self.options.max_points is not None and len(points) > self.options.max_points:
            keep = np.random.default_rng(i).choice(len(points), self.options.max_points, replace=False)
            points = points[np.sort(keep)]  # the same subset under every pose set
        for ps, T_world_from_lidar in self._posed(lidar, t):
            self._log(f"world/{ps.name}/{lidar}", rr.Points3D(self._local(se3.transform_points(T_world_from_lidar,
                                                                                                 points)),
                                                              colors=[self.colors[ps.name]],
                                                              radii=rr.Radius.ui_points(1.5)))
        if len(self.boxes):
            self._log_boxes(t)

    def _log_boxes(self, t: int) -> None:
        from ..dynamic import boxes_at

        rr = self.rr
        live = boxes_at(self.boxes, t, include_static=True)
        quat_xyzw = se3.to_quat_xyzw(live.T_world_from_box) if len(live) else np.zeros((0, 4))
        colors = [MOVING_RGB if m else STATIC_RGB for m in np.asarray(live.moving, bool)]
        self._log("world/boxes", rr.Boxes3D(centers=self._local(live.T_world_from_box[:, :3, 3]),
                                            half_sizes=np.asarray(live.size_lwh, np.float32) / 2,
                                            quaternions=[rr.Quaternion(xyzw=q) for q in quat_xyzw],
                                            colors=colors, labels=[str(c) for c in live.category]))

    def _log_image(self, t: int, camera: str, i: int) -> None:
        from ..downscale import downscale_rgb, downscale_valid

        rr = self.rr
        posed = list(self._posed(camera, t))
        if not posed:
            return
        f = self.options.image_downscale
        image = mask = None
        if self.options.images:
            image = rr.Image(downscale_rgb(self.scene.load_image(camera, i), f)).compress(
                jpeg_quality=self.options.jpeg_quality)
            dynamic = self.scene.load_mask(camera, i)
            if dynamic is not None:
                mask = rr.SegmentationImage((~downscale_valid(~dynamic, f)).astype(np.uint8))
        for ps, T_world_from_camera in posed:
            path = f"world/{ps.name}/{camera}"
            self._log(path, rr.Transform3D(translation=self._local(T_world_from_camera[:3, 3]),
                                           mat3x3=T_world_from_camera[:3, :3].astype(np.float32)))
            if image is not None:
                self._log(f"{path}/image", image)
            if mask is not None:
                self._log(f"{path}/image/mask", mask)

    def close(self) -> None:
        """Flush the stream and close the file (the footer is written then)."""
        self.rec.flush()
        self.rec.disconnect()


def spawn_viewer(path: Path) -> None:
    """Open the Rerun viewer on `path` in the background (the `rerun` program of rerun-sdk)."""
    import subprocess
    import sys

    subprocess.Popen([sys.executable, "-m", "rerun", str(path)], start_new_session=True)


__all__ = ["TIMELINE", "ViewOptions", "frame_events", "require_rerun", "rerun_pinhole_K", "selected_frames",
           "spawn_viewer", "world_origin", "write_recording"]
