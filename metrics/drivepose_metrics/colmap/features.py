"""SIFT features and verified matches of a scene's camera images in a COLMAP database (pose-independent, cached).

One database per scene and feature configuration, in `<cache>/features-<key>/database.db`, covering every frame
of the selected cameras; every pose set and every subsequence reuses it (a subsequence triangulates only its own
images). It is built under the lock `<cache>/.features-<key>.lock`, so processes that ask for it at the same time
(the bench's workers) wait for one build and then only read it; it is never replaced once complete. The key
hashes the image names, sizes and modification times (images and masks), the COLMAP camera of each sensor, the
feature/matching fields of the config and the pycolmap version.

Image names in the database are paths relative to `SCENE/sensors/` (`cam_front/data/000012.png`), so the image
folder handed to COLMAP is `SCENE/sensors`. Cameras: one COLMAP camera per sensor, `PINHOLE` for pinhole sensors
and `FULL_OPENCV` (k1 k2 p1 p2 k3, k4 = k5 = k6 = 0) for OpenCV-distorted ones (`OPENCV` when k3 = 0), with
cx, cy shifted by +0.5: drivepose intrinsics use OpenCV's pixel centres, COLMAP puts pixel (0, 0)'s centre at
(0.5, 0.5). COLMAP has no MEI (unified omnidirectional) model: `mei` cameras (KITTI-360's fisheyes) are left out
of the triangulation when the cameras are not configured (their reason is in the metric's `details` under
`cameras_left_out`), and a configured `mei` camera makes the metric unavailable. Resampling the fisheye images to
a pinhole view is not done: it would score interpolated pixels over a fraction of the field of view.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivepose.errors import MetricUnavailableError
from drivepose.progress import Progress

from .._cache import CACHE_VERSION, STATS, digest, exclusive, subset
from .._config import FEATURE_FIELDS, TriangulationConfig

CHUNK_IMAGES = 24  # images per extraction call (progress granularity)
DONE_FILE = "features.json"
_ANNOUNCED: set[str] = set()  # feature databases whose reuse this process has already logged


@dataclass(frozen=True)
class ImageEntry:
    name: str  # relative to SCENE/sensors, the name in the COLMAP database
    sensor: str
    index: int
    timestamp_ns: int
    path: Path
    mask_path: Path | None


@dataclass
class FeatureDatabase:
    path: Path  # database.db
    image_root: Path  # SCENE/sensors
    key: str
    cached: bool  # True when it was reused
    stats: dict[str, Any] = field(default_factory=dict)


MIN_PYCOLMAP = (4, 0)  # rigs/frames API, match_image_pairs with TwoViewGeometryOptions (tested with 4.2.1)


def quiet_colmap() -> None:
    """Check pycolmap's version and keep COLMAP's glog INFO and WARNING lines off stderr (errors still show)."""
    import pycolmap

    version = tuple(int(x) for x in pycolmap.__version__.split(".")[:2] if x.isdigit())
    if version < MIN_PYCOLMAP:
        raise MetricUnavailableError(f"pycolmap {pycolmap.__version__} is too old (needs the COLMAP 4 rig/frame API)",
                                     "pycolmap", "pip install 'pycolmap>=4'")
    pycolmap.logging.minloglevel = max(int(pycolmap.logging.minloglevel), 2)


@contextlib.contextmanager
def colmap_step(what: str, where: str):
    """Turn a failure inside COLMAP into a metric that is unavailable, with COLMAP's message."""
    try:
        yield
    except (RuntimeError, ValueError) as e:
        raise MetricUnavailableError(f"COLMAP {what} failed: {str(e).strip().splitlines()[-1] if str(e) else e!r}",
                                     where) from e


def colmap_camera(scene: Any, sensor: str) -> tuple[str, list[float]]:
    """COLMAP model name and parameters of a camera sensor (COLMAP pixel convention: cx, cy + 0.5)."""
    cam = scene.sensors[sensor].camera
    K = cam.K
    if abs(K[0, 1]) > 1e-9:
        raise MetricUnavailableError(f"camera {sensor} has a skewed K (K[0,1] = {K[0, 1]:g}); COLMAP has no skew",
                                     f"sensor {sensor}", "resample the images to a skew-free camera")
    if cam.model not in ("pinhole", "opencv"):
        raise MetricUnavailableError(f"camera {sensor} uses the {cam.model} model, which COLMAP does not have",
                                     f"sensor {sensor}", "leave the camera out of the metric's cameras")
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5
    if not cam.is_distorted:
        return "PINHOLE", [fx, fy, cx, cy]
    k1, k2, p1, p2, k3 = cam.coeffs
    if k3 == 0.0:
        return "OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2]
    return "FULL_OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]


def cameras_left_out(scene: Any, config: TriangulationConfig) -> dict[str, str]:
    """{camera: why} for the cameras without a COLMAP model, when `config.cameras` is empty (all cameras)."""
    if config.cameras:
        return {}
    out = {}
    for cam in scene.cameras():
        try:
            colmap_camera(scene, cam)
        except MetricUnavailableError as e:
            out[cam] = e.what
    return out


def scene_images(scene: Any, config: TriangulationConfig) -> list[ImageEntry]:
    """Every frame of the configured cameras (all cameras COLMAP can model when `config.cameras` is empty)."""
    left_out = cameras_left_out(scene, config)
    cameras = list(config.cameras) or [c for c in scene.cameras() if c not in left_out]
    unknown = [c for c in cameras if c not in scene.cameras()]
    if unknown:
        raise MetricUnavailableError(f"scene has no camera {unknown[0]!r}", str(scene.path),
                                     f"set cameras to some of {scene.cameras()} (or leave it empty)")
    if not cameras and left_out:
        cam, why = next(iter(left_out.items()))
        raise MetricUnavailableError(f"no camera COLMAP can model ({why})", str(scene.path))
    root = Path(scene.path) / "sensors"
    images = []
    for cam in cameras:
        for f in scene.frames(cam):
            mask = f.mask_path if config.use_masks else None
            images.append(ImageEntry(Path(os.path.relpath(f.path, root)).as_posix(), cam, f.index, f.timestamp_ns,
                                     Path(f.path), Path(mask) if mask is not None else None))
    return images


def feature_key(scene: Any, images: list[ImageEntry], config: TriangulationConfig) -> str:
    import pycolmap

    files = []
    for im in images:
        entry = [im.name]
        for p in (im.path, im.mask_path):
            if p is not None:
                st = os.stat(p)
                entry += [st.st_size, st.st_mtime_ns]
        files.append(entry)
    cams = {s: colmap_camera(scene, s) for s in sorted({im.sensor for im in images})}
    return digest(CACHE_VERSION, pycolmap.__version__, files, cams, subset(config, FEATURE_FIELDS))


def image_pairs(images: list[ImageEntry], config: TriangulationConfig) -> list[tuple[str, str]]:
    """Pairs to match: exhaustive, or for a driving rig sequential pairs within each camera (`match_window` frames
    ahead) plus cross-camera pairs whose timestamps are within `cross_camera_window` frame periods."""
    if config.pairing == "exhaustive":
        return [(a.name, b.name) for i, a in enumerate(images) for b in images[i + 1:]]
    by_cam: dict[str, list[ImageEntry]] = {}
    for im in images:
        by_cam.setdefault(im.sensor, []).append(im)
    for lst in by_cam.values():
        lst.sort(key=lambda e: e.timestamp_ns)
    pairs = []
    for lst in by_cam.values():
        for i, a in enumerate(lst):
            for b in lst[i + 1:i + 1 + max(int(config.match_window), 0)]:
                pairs.append((a.name, b.name))
    periods = [np.median(np.diff([e.timestamp_ns for e in lst])) for lst in by_cam.values() if len(lst) > 1]
    window_ns = float(np.median(periods)) * config.cross_camera_window if periods else 0.0
    cams = list(by_cam)
    for ia, ca in enumerate(cams):
        for cb in cams[ia + 1:]:
            tb = np.array([e.timestamp_ns for e in by_cam[cb]], dtype=np.int64)
            for a in by_cam[ca]:
                lo = np.searchsorted(tb, a.timestamp_ns - window_ns, side="left")
                hi = np.searchsorted(tb, a.timestamp_ns + window_ns, side="right")
                pairs.extend((a.name, by_cam[cb][j].name) for j in range(lo, hi))
    return pairs


def _write_masks(images: list[ImageEntry], folder: Path) -> None:
    """COLMAP masks: `<folder>/<image name>.png`, black (0) where no features may be extracted."""
    from PIL import Image

    for im in images:
        with Image.open(im.mask_path) as m:
            dynamic = np.asarray(m.convert("L")) > 127
        target = folder / f"{im.name}.png"
        target.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(np.where(dynamic, 0, 255).astype(np.uint8)).save(target)


def _extract(db_path: Path, image_root: Path, images: list[ImageEntry], scene: Any, config: TriangulationConfig,
             mask_root: Path, progress: Progress) -> None:
    import pycolmap

    by_cam: dict[str, list[ImageEntry]] = {}
    for im in images:
        by_cam.setdefault(im.sensor, []).append(im)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.sift.max_num_features = int(config.max_features)
    # One thread: COLMAP numbers the images in the order their extraction finishes, and the image ids orient each
    # pair for RANSAC verification. With several threads two fresh runs verified 0.4-2.4 % of the pairs differently
    # on the default scene, which moved P->M by up to 0.9 %. docs/metrics.md, "Reproducibility".
    extraction.num_threads = 1
    extraction.use_gpu = False
    with progress.task("SIFT features", total=len(images)) as task:
        for cam, lst in by_cam.items():
            model, params = colmap_camera(scene, cam)
            masked = [im for im in lst if im.mask_path is not None]
            if masked:
                _write_masks(masked, mask_root)
            camera_id = -1
            for start in range(0, len(lst), CHUNK_IMAGES):
                chunk = lst[start:start + CHUNK_IMAGES]
                reader = pycolmap.ImageReaderOptions()
                reader.camera_model = model
                reader.camera_params = ",".join(repr(float(p)) for p in params)
                if masked:
                    reader.mask_path = str(mask_root)
                if camera_id > 0:
                    reader.existing_camera_id = camera_id
                with colmap_step("feature extraction", f"{cam}: {chunk[0].name} .. {chunk[-1].name}"):
                    pycolmap.extract_features(db_path, image_root, image_names=[im.name for im in chunk],
                                              camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                              extraction_options=extraction, device=pycolmap.Device.cpu)
                if camera_id < 0:
                    with pycolmap.Database.open(db_path) as db:
                        camera_id = db.read_image_with_name(chunk[0].name).camera_id
                        cam_db = db.read_camera(camera_id)
                    if cam_db.model.name != model or not np.allclose(cam_db.params, params):
                        raise RuntimeError(f"COLMAP stored camera {cam_db.model.name} {cam_db.params} for {cam}, "
                                           f"expected {model} {params}")
                task.advance(len(chunk))


def _match(db_path: Path, pairs: list[tuple[str, str]], config: TriangulationConfig, folder: Path,
           progress: Progress) -> None:
    import pycolmap

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = int(config.num_threads)
    matching.use_gpu = False
    matching.sift.max_ratio = float(config.max_ratio)
    verification = pycolmap.TwoViewGeometryOptions()
    verification.min_num_inliers = int(config.min_num_inliers)
    verification.ransac.max_error = float(config.ransac_max_error_px)
    verification.ransac.random_seed = 0  # reproducible verification (the cache makes it so per scene anyway)
    blocks = max(1, min(10, len(pairs) // 200))
    size = -(-len(pairs) // blocks)
    with progress.task("SIFT matching", total=len(pairs)) as task:
        for b in range(blocks):
            block = pairs[b * size:(b + 1) * size]
            if not block:
                continue
            pairs_path = folder / f"pairs-{b:02d}.txt"
            pairs_path.write_text("".join(f"{a} {c}\n" for a, c in block))
            pairing = pycolmap.ImportedPairingOptions()
            pairing.match_list_path = str(pairs_path)
            with colmap_step("matching", str(db_path)):
                pycolmap.match_image_pairs(db_path, matching_options=matching, pairing_options=pairing,
                                           verification_options=verification, device=pycolmap.Device.cpu)
            pairs_path.unlink()
            task.advance(len(block))


def ensure_features(scene: Any, config: TriangulationConfig, cache: Path, progress: Progress) -> FeatureDatabase:
    """The scene's feature database for `config`: reused when cached, else extracted and matched (atomically,
    under a lock: processes asking at once get one database, built once)."""
    quiet_colmap()
    images = scene_images(scene, config)
    spaced = [im.name for im in images if any(c.isspace() for c in im.name)]
    if spaced:  # COLMAP's pair lists are whitespace-separated
        raise MetricUnavailableError(f"image name {spaced[0]!r} contains whitespace, which COLMAP pair lists cannot "
                                     "hold", str(scene.path), "rename the sensor")
    if len(images) < 2:
        raise MetricUnavailableError(f"{len(images)} camera images; triangulation needs at least 2", str(scene.path))
    key = feature_key(scene, images, config)
    folder = Path(cache) / f"features-{key}"
    image_root = Path(scene.path) / "sensors"
    found = _reuse(folder, key, image_root, progress)
    if found is not None:
        return found
    # Built by one process at a time: another worker building the same database finishes it first and this one
    # reuses it (building it twice would rename a second copy over the first while it is being read).
    with exclusive(Path(cache) / f".features-{key}.lock"):
        found = _reuse(folder, key, image_root, progress)
        if found is not None:
            return found
        return _build(folder, key, image_root, images, scene, config, progress)


def _reuse(folder: Path, key: str, image_root: Path, progress: Progress) -> FeatureDatabase | None:
    import json

    done = folder / DONE_FILE
    if not (done.is_file() and (folder / "database.db").is_file()):
        return None
    STATS["features.reused"] += 1
    if key not in _ANNOUNCED:
        _ANNOUNCED.add(key)
        progress.log(f"SIFT features and matches: reusing {folder}")
    return FeatureDatabase(folder / "database.db", image_root, key, True, json.loads(done.read_text()))


def _build(folder: Path, key: str, image_root: Path, images: list[ImageEntry], scene: Any,
           config: TriangulationConfig, progress: Progress) -> FeatureDatabase:
    from drivepose.atomic import atomic_directory, write_json

    STATS["features.computed"] += 1
    _ANNOUNCED.add(key)
    t0 = time.perf_counter()
    with atomic_directory(folder, overwrite=True) as tmp:
        db_path = tmp / "database.db"
        _extract(db_path, image_root, images, scene, config, tmp / "masks", progress)
        t1 = time.perf_counter()
        pairs = image_pairs(images, config)
        _match(db_path, pairs, config, tmp, progress)
        t2 = time.perf_counter()
        import pycolmap

        with pycolmap.Database.open(db_path) as db:
            stats = {"images": db.num_images(), "keypoints": db.num_keypoints(), "pairs_matched": len(pairs),
                     "pairs_verified": _count_verified(db), "inlier_matches": db.num_inlier_matches(),
                     "extraction_s": round(t1 - t0, 3), "matching_s": round(t2 - t1, 3)}
        shutil.rmtree(tmp / "masks", ignore_errors=True)
        write_json(tmp / DONE_FILE, stats)
    return FeatureDatabase(folder / "database.db", image_root, key, False, stats)


def _count_verified(db: Any) -> int:
    try:
        _, geometries = db.read_two_view_geometries()
        return int(sum(1 for g in geometries if len(g.inlier_matches) > 0))
    except Exception:  # noqa: BLE001 - the binding's return type changed across versions; the count is informative only
        return int(db.num_verified_image_pairs())
