"""PNG figures of a calibration (matplotlib, `pip install 'drivepose[plots]'`), written by `drivepose plot`:

- `<camera>-<frame>.png`: the LiDAR scan nearest in time to one image, projected into it under each pose set, one
  panel per pose set stacked top to bottom, points coloured by depth (one colour scale and bar for all panels),
  dynamic pixels shaded and their points left out: the before/after pictures of a calibration paper;
- `<camera>-errors.png` (with a reference pose set): the rotation and translation error of the camera's pose against
  the reference at every frame of the camera, one line per pose set, the plotted frames marked.

Figures are drawn with `matplotlib.figure.Figure` and the Agg canvas (the global backend is left alone) and written
atomically.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..errors import DriveposeError, MissingDependencyError
from ..geometry import se3
from .project import Projection, covers, lidar_in_image, nearest_frame

DEFAULT_FRAME_COUNT = 3
DPI = 100
COLORMAP = "turbo_r"  # near points warm, far points cool
MASK_RGBA = (1.0, 0.0, 1.0, 0.3)  # dynamic pixels: a faint magenta
INSTALL_HINT = "pip install 'drivepose[plots]' (or pip install matplotlib)"


def require_matplotlib() -> None:
    """Raise `MissingDependencyError` naming the extra to install when matplotlib is missing."""
    try:
        import matplotlib  # noqa: F401
    except ModuleNotFoundError:
        raise MissingDependencyError("drivepose plot needs matplotlib, which is not installed", "drivepose plot",
                                     INSTALL_HINT) from None


def select_frames(n_frames: int, spec: str | None, count: int = DEFAULT_FRAME_COUNT) -> list[int]:
    """Frame indices from `spec`: comma-separated indices (`0,7,14`), a range `start:stop[:step]`, or None for
    `count` frames evenly spaced over the drive."""
    if n_frames == 0:
        return []
    if spec is None or not spec.strip():
        return sorted({int(round(x)) for x in np.linspace(0, n_frames - 1, min(count, n_frames))})
    try:
        if ":" in spec:
            parts = [int(p) if p.strip() else None for p in spec.split(":")]
            if len(parts) > 3:
                raise ValueError(spec)
            indices = list(range(n_frames))[slice(*parts)]
        else:
            indices = [int(p) for p in spec.split(",") if p.strip()]
    except ValueError:
        raise DriveposeError(f"cannot read frames {spec!r}", "--frames",
                             "give frame indices (0,7,14) or a range start:stop[:step]") from None
    bad = [i for i in indices if not 0 <= i < n_frames]
    if bad or not indices:
        raise DriveposeError(f"frame {bad[0] if bad else spec!r} is not a frame of the camera", "--frames",
                             f"use indices 0..{n_frames - 1}")
    return list(dict.fromkeys(indices))


def _save(fig: Any, path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from ..atomic import atomic_path

    FigureCanvasAgg(fig)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI)
    return path


def _panel_width_px(width: int, requested: int | None = None) -> int:
    """`requested`, else the image's width with small images enlarged to 480 pixels and large ones shrunk to 1400."""
    if requested is not None:
        if requested < 16:
            raise DriveposeError(f"panel width {requested} px is too small", "--panel-width",
                                 "give at least 16 pixels")
        return int(requested)
    return int(np.clip(width, 480, 1400))


def _marker_size(width: int, panel_width_px: int) -> float:
    """matplotlib scatter size (points²) of a dot 2.5 to 6 screen pixels wide (about 2 image pixels)."""
    scale = panel_width_px / width
    diameter_px = float(np.clip(2.0 * scale, 2.5, 6.0))
    return (diameter_px * 72.0 / DPI) ** 2


def _depth_limit(projections: Sequence[Projection | None], max_depth_m: float | None) -> float:
    if max_depth_m is not None:
        return float(max_depth_m)
    depths = [p.depth_m for p in projections if p is not None and len(p)]
    if not depths:
        return 1.0
    return float(max(5.0, 5.0 * np.ceil(np.percentile(np.concatenate(depths), 95) / 5.0)))


def camera_errors(pose_set: Any, reference: Any, camera: str, timestamps_ns: np.ndarray) -> tuple[np.ndarray, ...]:
    """(times kept, rotation deg, translation m) of the camera pose of `pose_set` against `reference` at the given
    times that both pose sets cover."""
    t = np.asarray(timestamps_ns, dtype=np.int64)
    keep = np.array([covers(pose_set, camera, x) and covers(reference, camera, x) for x in t], bool)
    t = t[keep]
    if not len(t):
        return t, np.zeros(0), np.zeros(0)
    rotation_deg, translation_m = se3.relative_error(pose_set.T_world_from_sensor(camera, t),
                                                     reference.T_world_from_sensor(camera, t))
    return t, rotation_deg, translation_m


def overlay_figure(scene: Any, pose_sets: Sequence[Any], camera: str, i: int, lidar: str, path: Path,
                   reference: Any | None = None, max_depth_m: float | None = None,
                   panel_width_px: int | None = None) -> dict[str, Any]:
    """Write the PNG of image `i` of `camera` with the nearest `lidar` scan projected under each pose set (one
    panel each); returns what was drawn: the frame, the scan, the number of points per pose set and, with a
    reference, the camera pose error of each pose set at the image time."""
    fig, info = draw_overlay(scene, pose_sets, camera, i, lidar, reference, max_depth_m, panel_width_px)
    _save(fig, path)
    return {**info, "file": str(path)}


def draw_overlay(scene: Any, pose_sets: Sequence[Any], camera: str, i: int, lidar: str, reference: Any | None = None,
                 max_depth_m: float | None = None, panel_width_px: int | None = None) -> tuple[Any, dict[str, Any]]:
    """The figure of `overlay_figure` (one image panel per pose set, then the colour bar) and its summary;
    `panel_width_px` is the width of each image panel in the PNG (default: see `_panel_width_px`)."""
    from matplotlib.figure import Figure

    sensor = scene.sensors[camera]
    t_image = int(scene.frames(camera).timestamps_ns[i])
    j = nearest_frame(scene.frames(lidar).timestamps_ns, t_image)
    t_scan = int(scene.frames(lidar).timestamps_ns[j])
    mask = scene.load_mask(camera, i)
    scan = scene.load_points(lidar, j)  # loaded once, posed by each pose set
    projections: list[Projection | None] = []
    for ps in pose_sets:
        posed = covers(ps, camera, t_image) and covers(ps, lidar, t_scan)
        projections.append(lidar_in_image(scene, ps, camera, i, lidar, mask, max_depth_m, points_lidar=scan)[0]
                           if posed else None)
    errors: dict[str, dict[str, float]] = {}
    if reference is not None:
        for ps in pose_sets:
            _, rot, trans = camera_errors(ps, reference, camera, np.array([t_image]))
            if len(rot):
                errors[ps.name] = {"rotation_deg": float(rot[0]), "translation_m": float(trans[0])}
    panel_px = _panel_width_px(sensor.width, panel_width_px)
    panel_w = panel_px / DPI
    panel_h = panel_w * sensor.height / sensor.width
    fig = Figure(figsize=(panel_w + 1.3, len(pose_sets) * (panel_h + 0.3) + 0.45), constrained_layout=True)
    axes = fig.subplots(len(pose_sets), 1, squeeze=False)[:, 0]
    _draw_panels(axes, scene.load_image(camera, i), mask, pose_sets, projections, errors, reference,
                 _depth_limit(projections, max_depth_m), _marker_size(sensor.width, panel_px))
    offset_ms = (t_scan - t_image) * 1e-6
    fig.suptitle(f"{scene.name}: {camera} frame {i}, {lidar} scan {j} ({offset_ms:+.0f} ms)", fontsize=10)
    info = {"index": i, "timestamp_ns": t_image, "scan_index": j, "scan_offset_ms": offset_ms,
            "points": {ps.name: None if p is None else len(p) for ps, p in zip(pose_sets, projections)},
            "errors": errors}
    return fig, info


def _draw_panels(axes: Sequence[Any], rgb: np.ndarray, mask: np.ndarray | None, pose_sets: Sequence[Any],
                 projections: Sequence[Projection | None], errors: dict[str, dict[str, float]],
                 reference: Any | None, depth_limit_m: float, marker_size: float) -> None:
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    norm = Normalize(0.0, depth_limit_m)
    height, width = rgb.shape[:2]
    grey = rgb.astype(np.float64) @ [0.299, 0.587, 0.114]  # a grey image: the colours are the depths
    extent = (-0.5, width - 0.5, height - 0.5, -0.5)  # pixel centres at integers, as OpenCV
    for ax, ps, proj in zip(axes, pose_sets, projections):
        ax.imshow(grey, cmap="gray", vmin=0.0, vmax=255.0, extent=extent, interpolation="nearest")
        if mask is not None and mask.any():
            overlay = np.zeros(mask.shape + (4,))
            overlay[mask] = MASK_RGBA
            ax.imshow(overlay, extent=extent, interpolation="nearest")
        title = ps.name
        if proj is None:
            ax.text(0.5, 0.5, f"no pose of {ps.name} at this time", transform=ax.transAxes, ha="center",
                    va="center", color="white", fontsize=10, bbox={"facecolor": "black", "alpha": 0.6})
        else:
            ax.scatter(proj.uv[:, 0], proj.uv[:, 1], c=proj.depth_m, cmap=COLORMAP, norm=norm, s=marker_size,
                       linewidths=0)
            title += f": {len(proj)} points"
        if ps.name in errors and ps.name != reference.name:
            e = errors[ps.name]
            title += f"; camera vs {reference.name}: {e['rotation_deg']:.2f}°, {100 * e['translation_m']:.1f} cm"
        ax.set_title(title, fontsize=9, loc="left")
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_axis_off()
    axes[0].figure.colorbar(ScalarMappable(norm=norm, cmap=COLORMAP), ax=list(axes), label="depth (m)",
                            fraction=0.05, pad=0.02, extend="max")


def error_figure(scene: Any, pose_sets: Sequence[Any], reference: Any, camera: str, marked: Sequence[int],
                 path: Path) -> dict[str, Any]:
    """Rotation and translation error of the camera pose of each pose set against `reference` over the camera's
    frames, the frames `marked` drawn as vertical lines; returns the mean and max error per pose set."""
    from matplotlib.figure import Figure

    t_all = scene.frames(camera).timestamps_ns
    t0 = int(t_all[0])
    fig = Figure(figsize=(8.0, 4.8), constrained_layout=True)
    rot_ax, trans_ax = fig.subplots(2, 1, sharex=True)
    summary: dict[str, dict[str, float] | None] = {}
    for ps in pose_sets:
        if ps.name == reference.name:
            continue
        t, rot, trans = camera_errors(ps, reference, camera, t_all)
        if not len(t):
            summary[ps.name] = None
            continue
        seconds = (t - t0) * 1e-9
        rot_ax.plot(seconds, rot, linewidth=1.2, label=ps.name)
        trans_ax.plot(seconds, 100.0 * trans, linewidth=1.2, label=ps.name)
        summary[ps.name] = {"frames": int(len(t)), "rotation_deg_mean": float(rot.mean()),
                            "rotation_deg_max": float(rot.max()), "translation_m_mean": float(trans.mean()),
                            "translation_m_max": float(trans.max())}
    for ax in (rot_ax, trans_ax):
        top = max((float(np.max(line.get_ydata())) for line in ax.lines), default=0.0)
        ax.set_ylim(0.0, max(1.15 * top, 1e-3))
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=8)
        for i in marked:
            ax.axvline((int(t_all[i]) - t0) * 1e-9, color="#999999", linewidth=0.8, linestyle=":")
    rot_ax.set_ylabel("rotation error (°)")
    trans_ax.set_ylabel("translation error (cm)")
    trans_ax.set_xlabel(f"time (s) from {camera} frame 0")
    fig.suptitle(f"{scene.name}: {camera} pose vs {reference.name} (dotted: the plotted frames)", fontsize=10)
    _save(fig, path)
    return {"file": str(path), "pose_sets": summary}


def write_plots(scene: Any, pose_sets: Sequence[str], camera: str | None, frames: str | None, out: Path,
                progress: Any, lidar: str | None = None, reference: str | None = None,
                max_depth_m: float | None = None, panel_width_px: int | None = None) -> dict[str, Any]:
    """Every figure of `drivepose plot` for `scene` under `out`; returns a JSON-ready summary with the written
    files. `camera` defaults to the scene's first camera, `lidar` to its first LiDAR."""
    require_matplotlib()
    camera = camera or _first(scene.cameras(), "camera", scene)
    if camera not in scene.cameras():
        raise DriveposeError(f"scene has no camera {camera!r}", str(scene.path), f"use one of {scene.cameras()}")
    lidar = lidar or _first(scene.lidars(), "LiDAR", scene)
    if lidar not in scene.lidars():
        raise DriveposeError(f"scene has no LiDAR {lidar!r}", str(scene.path), f"use one of {scene.lidars()}")
    loaded = [scene.pose_set(name) for name in pose_sets]
    ref = scene.pose_set(reference) if reference else None
    indices = select_frames(len(scene.frames(camera)), frames)
    _panel_width_px(1, panel_width_px)  # a bad width fails before any file is written
    out = Path(out)
    summary: dict[str, Any] = {"scene": str(scene.path), "camera": camera, "lidar": lidar,
                               "pose_sets": list(pose_sets), "reference": reference, "out": str(out), "frames": []}
    with progress.task(f"plot {camera}", total=len(indices) + (ref is not None)) as task:
        for i in indices:
            path = out / f"{camera}-{i:06d}.png"
            summary["frames"].append(overlay_figure(scene, loaded, camera, i, lidar, path, ref, max_depth_m,
                                                    panel_width_px))
            task.advance(1)
        if ref is not None:
            summary["errors"] = error_figure(scene, loaded, ref, camera, indices, out / f"{camera}-errors.png")
            task.advance(1)
    summary["files"] = [f["file"] for f in summary["frames"]] + ([summary["errors"]["file"]] if ref else [])
    return summary


def _first(names: Sequence[str], kind: str, scene: Any) -> str:
    if not names:
        raise DriveposeError(f"scene has no {kind}", str(scene.path), f"plot needs a scene with a {kind}")
    return names[0]


__all__ = ["camera_errors", "draw_overlay", "error_figure", "overlay_figure", "require_matplotlib", "select_frames",
           "write_plots"]
