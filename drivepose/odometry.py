"""LiDAR odometry with KISS-ICP (the `kiss-icp` package, an optional dependency: `pip install 'drivepose[kiss-icp]'`).

Shared by the `kiss-icp` optimizer and the nuScenes adapter's `--recover-z kiss-icp`.

```python
from drivepose.odometry import kiss_icp_odometry

T_first_from_lidar = kiss_icp_odometry(scans, timestamps_ns, max_range_m=80.0, progress=progress)  # (N, 4, 4)
```

- `scans` are (N, >= 3) arrays in the LiDAR frame (the first three columns are x, y, z), registered in order;
  non-finite rows are dropped. The result is each scan's pose relative to the first one, at its timestamp.
- KISS-ICP's defaults are kept unless overridden: `max_range_m` 100, `min_range_m` 0, voxel size = max range / 100,
  its adaptive threshold and constant-velocity model. `options` sets any other field of kiss-icp's `KISSConfig` by its
  dotted name (`{"adaptive_threshold.initial_threshold": 1.0}`) or as nested mappings.
- Deskewing (motion compensation inside a sweep) runs when `per_point_times` is given: one array of per-point times
  per scan, in seconds relative to that scan's timestamp (e.g. the `time_offset_s` column of PandaSet scenes).
  KISS-ICP normalises them to the scan's [earliest, latest] point and deskews every point to the *latest* one with
  its constant-velocity motion (the previous scan-to-scan motion); its pose is the sensor's at that latest time. It
  is moved back to the scan's timestamp with the same motion model, `T(t) = T(t_latest) exp((s(t) - 1) log delta)`,
  so the result always refers to `timestamps_ns`. Without per-point times (already motion-compensated scans, or
  sensors that do not record them) deskewing is off.
- Threads: kiss-icp (TBB) fixes its thread count the first time it runs in a process; `max_threads=0` lets it use
  every core.
"""
from __future__ import annotations

from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from .errors import ConfigError, DriveposeError, MissingDependencyError, OptimizerDivergedError
from .geometry import se3

INSTALL_HINT = "pip install 'drivepose[kiss-icp]'"
MIN_POINTS = 10  # fewer points than this in a scan (after range cropping is up to kiss-icp) cannot register


def require_kiss_icp(needed_by: str = "KISS-ICP odometry", where: str = "drivepose.odometry",
                     alternative: str | None = None) -> Any:
    """Import and return the `kiss_icp` package, or raise `MissingDependencyError` naming the extra to install."""
    try:
        import kiss_icp
        import kiss_icp.config
        import kiss_icp.kiss_icp
    except ImportError:
        fix = INSTALL_HINT + (f" ({alternative})" if alternative else "")
        raise MissingDependencyError(f"{needed_by} needs the kiss-icp package, which is not installed", where,
                                     fix) from None
    return kiss_icp


def kiss_icp_version() -> str | None:
    """The installed kiss-icp version, or None."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("kiss-icp")
    except PackageNotFoundError:
        return None


def _flatten(options: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """`{"mapping": {"voxel_size": 1}}` and `{"mapping.voxel_size": 1}` alike -> `{"mapping.voxel_size": 1}`."""
    flat: dict[str, Any] = {}
    for key, value in options.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(_flatten(value, name + "."))
        else:
            flat[name] = value
    return flat


def kiss_icp_config(max_range_m: float | None = None, min_range_m: float | None = None,
                    voxel_size_m: float | None = None, deskew: bool = False, max_threads: int = 0,
                    options: Mapping[str, Any] | None = None) -> Any:
    """A kiss-icp `KISSConfig`: its defaults, the given values, then `options` (dotted field names)."""
    require_kiss_icp()
    from kiss_icp.config import KISSConfig

    cfg = KISSConfig()
    if max_range_m is not None:
        cfg.data.max_range = float(max_range_m)
    if min_range_m is not None:
        cfg.data.min_range = float(min_range_m)
    cfg.data.deskew = bool(deskew)
    if voxel_size_m is not None:
        cfg.mapping.voxel_size = float(voxel_size_m)
    cfg.registration.max_num_threads = int(max_threads)
    for key, value in _flatten(options or {}).items():
        node = cfg
        parts = str(key).split(".")
        for p in parts[:-1]:
            if not hasattr(node, p):
                raise ConfigError(f"kiss-icp has no config section {p!r} (in {key!r})", "kiss-icp options",
                                  "use dotted KISSConfig names, e.g. adaptive_threshold.initial_threshold")
            node = getattr(node, p)
        leaf = parts[-1]
        if not hasattr(type(node), "model_fields") or leaf not in type(node).model_fields or \
                hasattr(type(getattr(node, leaf)), "model_fields"):  # unknown, or a whole section
            raise ConfigError(f"kiss-icp has no config field {key!r}", "kiss-icp options",
                              "use dotted KISSConfig names, e.g. adaptive_threshold.initial_threshold")
        setattr(node, leaf, value)
    if not cfg.data.max_range > cfg.data.min_range >= 0:
        raise ConfigError(f"kiss-icp needs max_range > min_range >= 0, got {cfg.data.max_range} and "
                          f"{cfg.data.min_range}", "kiss-icp options")
    if cfg.mapping.voxel_size is None:  # kiss-icp's own default (kiss_icp.config.load_config)
        cfg.mapping.voxel_size = float(cfg.data.max_range) / 100.0
    if not cfg.mapping.voxel_size > 0:
        raise ConfigError(f"kiss-icp voxel size must be positive, got {cfg.mapping.voxel_size}", "kiss-icp options")
    return cfg


def kiss_icp_odometry(scans: Iterable[np.ndarray], timestamps_ns: Sequence[int] | np.ndarray,
                      per_point_times: Iterable[np.ndarray] | None = None, *, max_range_m: float | None = None,
                      min_range_m: float | None = None, voxel_size_m: float | None = None, max_threads: int = 0,
                      options: Mapping[str, Any] | None = None, progress: Any = None,
                      description: str = "KISS-ICP odometry", where: str = "KISS-ICP odometry") -> np.ndarray:
    """(N, 4, 4) float64 `T_first_from_lidar` of each scan at its timestamp (see the module docstring).

    Raises `MissingDependencyError` (before reading any scan) when kiss-icp is missing, `DriveposeError` for a scan
    that is not (N, >= 3) or has too few points, `OptimizerDivergedError` for non-finite poses.
    """
    require_kiss_icp()
    from kiss_icp.kiss_icp import KissICP

    from .progress import NullProgress

    t = np.asarray(timestamps_ns)
    if t.ndim != 1 or not np.issubdtype(t.dtype, np.integer) or len(t) == 0:
        raise DriveposeError(f"timestamps_ns must be a non-empty 1-D integer array of ns, got {t.dtype} {t.shape}",
                             where)
    t = t.astype(np.int64)
    if len(t) > 1 and not (np.diff(t) > 0).all():
        raise DriveposeError("scan timestamps are not strictly increasing", where, "register scans in time order")
    deskew = per_point_times is not None
    cfg = kiss_icp_config(max_range_m, min_range_m, voxel_size_m, deskew, max_threads, options)
    odometry = KissICP(cfg)
    times_iter = iter(per_point_times) if deskew else None
    poses: list[np.ndarray] = []
    progress = progress or NullProgress()
    with progress.task(description, total=len(t)) as task:
        for i, scan in enumerate(scans):
            if i >= len(t):
                raise DriveposeError(f"more scans than timestamps ({len(t)})", where)
            pts = np.asarray(scan)
            if pts.ndim != 2 or pts.shape[1] < 3:
                raise DriveposeError(f"scan {i} has shape {pts.shape}, expected (N, >= 3)", where)
            xyz = pts[:, :3].astype(np.float64)
            finite = np.isfinite(xyz).all(axis=1)
            stamps = np.zeros(0)
            if deskew:
                try:
                    stamps = np.asarray(next(times_iter), dtype=np.float64).reshape(-1)
                except StopIteration:
                    raise DriveposeError(f"per_point_times ends before scan {i}", where) from None
                if len(stamps) != len(pts):
                    raise DriveposeError(f"scan {i} has {len(pts)} points but {len(stamps)} per-point times", where)
                finite &= np.isfinite(stamps)
                stamps = stamps[finite]
            xyz = xyz[finite]
            if len(xyz) < MIN_POINTS:
                raise DriveposeError(f"scan {i} (t = {int(t[i])} ns) has {len(xyz)} finite points, too few to "
                                     f"register", where, "drop empty scans or check the LiDAR data")
            # kiss-icp deskews only when the times span an interval (and divides by its length)
            use_times = deskew and float(np.ptp(stamps)) > 0
            delta_before = np.array(odometry.last_delta, dtype=np.float64)
            odometry.register_frame(xyz, stamps if use_times else np.zeros(0))
            T = np.array(odometry.last_pose, dtype=np.float64)
            if use_times:
                # The pose is at the latest point's time; move it to the scan timestamp (relative time 0).
                s = (0.0 - stamps.min()) / np.ptp(stamps)
                T = T @ se3.exp((s - 1.0) * se3.log(delta_before))
            poses.append(T)
            task.advance(1)
    if len(poses) != len(t):
        raise DriveposeError(f"{len(poses)} scans for {len(t)} timestamps", where, "give one timestamp per scan")
    T_all = np.stack(poses)
    if not np.isfinite(T_all).all():
        bad = int(np.argmin(np.isfinite(T_all).all(axis=(1, 2))))
        raise OptimizerDivergedError(f"KISS-ICP odometry diverged (non-finite pose at scan {bad})", where,
                                     "check the scans (range limits, voxel size) and their order")
    # The first pose is the identity by construction (kiss-icp starts there), up to deskewing.
    T_all = se3.inverse(T_all[0]) @ T_all
    return se3.orthonormalize(T_all)


__all__ = ["kiss_icp_odometry", "kiss_icp_config", "kiss_icp_version", "require_kiss_icp", "INSTALL_HINT"]
