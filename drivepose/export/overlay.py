"""The README of a dataset-format export: which dataset files it replaces and how to overlay them.

A dataset export (`kitti360`, `nuscenes`, `pandaset`, `waymo`) writes only the files a pose set changes, at the
dataset's relative paths; unchanged files are never copied (PandaSet and Waymo may symlink them, so that the export
converts on its own). The README names the dataset root the scene was converted from and gives two ways to use the
files: overlay them on the dataset in place (the replaced files go to a backup folder), or build a merged view (a
tree of symlinks to the dataset with the written files in place of their links) and leave the dataset untouched.
Both commands skip the README itself and every symlink of the export. An adapter may write notes of its own to
`README.md` in its export folder: they are kept, after the list of files.
"""
from __future__ import annotations

import shlex
from pathlib import Path
from typing import Sequence

from ..atomic import write_text

README = "README.md"
# scene.json's `source` key naming the folder that the export's relative paths start from (default "root")
_ROOT_KEY = {"waymo": "component_dir"}
_ROOT_PLACEHOLDER = "/path/to/the/dataset"


def dataset_root(scene, fmt: str, adapter_overrides: Sequence[str] = ()) -> str | None:
    """The dataset folder that the export's paths are relative to: nuScenes' `export_source` when it is a dataroot
    (not a previous export, whose tables the export extends), else the folder recorded at conversion. None when
    unknown."""
    source = scene.meta.get("source") or {}
    for item in adapter_overrides:
        key, _, value = str(item).partition("=")
        given = Path(value.strip()).expanduser().absolute()
        if key.strip() == "export_source" and fmt == "nuscenes" and value.strip() and \
                (given / str(source.get("version", "")) / "scene.json").is_file():
            return str(given)
    root = source.get(_ROOT_KEY.get(fmt, "root"))
    return str(root) if root else None


def add_readme_note(folder: Path, text: str) -> None:
    """Append a paragraph to the notes of an export folder's README (an adapter's caveat about the files)."""
    path = Path(folder) / README
    before = path.read_text() if path.is_file() else ""
    write_text(path, before + ("\n" if before else "") + text.strip() + "\n")


def _listing(staging: Path) -> tuple[list[str], int]:
    """The regular files under `staging` (relative, sorted) and the number of symlinks."""
    written, links = [], 0
    for path in sorted(staging.rglob("*")):
        if path.is_symlink():
            links += 1
        elif path.is_file():
            written.append(path.relative_to(staging).as_posix())
    return written, links


def overlay_commands(root: str) -> tuple[str, str, str]:
    """Shell commands, run inside the export folder: overlay with a backup, undo, and a merged view."""
    q_root = shlex.quote(root.rstrip("/") or "/")
    backup = shlex.quote(root.rstrip("/") + ".before-drivepose")
    merged = shlex.quote(root.rstrip("/") + "-drivepose")
    copy = "rsync -a --no-links --exclude=/" + README
    overlay = f"{copy} --backup --backup-dir={backup} ./ {q_root}/"
    undo = f"rsync -a {backup}/ {q_root}/"
    merged_view = f"cp -as {q_root}/. {merged} && {copy} ./ {merged}/"
    return overlay, undo, merged_view


def write_overlay_readme(staging: Path, scene, pose_set_name: str, fmt: str, root: str | None) -> Path:
    """Write README.md into `staging` (the export's folder before it is moved into place)."""
    from .. import __version__

    path = staging / README
    notes = path.read_text().strip() if path.is_file() else ""  # the adapter's notes, kept below the files
    path.unlink(missing_ok=True)
    written, links = _listing(staging)
    tops = sorted({rel.split("/", 1)[0] + ("/" if "/" in rel else "") for rel in written})
    known = root is not None
    overlay, undo, merged_view = overlay_commands(root if known else _ROOT_PLACEHOLDER)
    lines = [
        f"# drivepose export: pose set `{pose_set_name}` as {fmt} files",
        "",
        f"Scene `{scene.path.resolve()}` ({scene.name}), pose set `{pose_set_name}`, drivepose {__version__}.",
        "",
        "These are the dataset files that the pose set changes, at their paths relative to the dataset folder that",
        f"holds {', '.join(f'`{t}`' for t in tops)}"
        + (f": `{root}` (the one the scene was converted from)." if known else
           " (replace `" + _ROOT_PLACEHOLDER + "` below with it)."),
        "Each one replaces the dataset's file of the same path; every other file of the dataset stays as it is and",
        "is not copied here.",
        "",
        *(f"- `{rel}`" for rel in written),
        "",
    ]
    if notes:
        lines += [notes, ""]
    if links:
        lines += [f"The {links} symlinks beside them point at the dataset's unchanged files, so that this folder",
                  f"converts as it is (`drivepose convert {fmt} .` from here). The commands below skip them.", ""]
    lines += [
        "## Overlay on the dataset",
        "",
        "Run inside this folder; the files replaced go to a backup folder (undo before overlaying another export,",
        "or the backup receives this export's files in place of the dataset's):",
        "",
        f"    {overlay}",
        "",
        "Undo:",
        "",
        f"    {undo}",
        "",
        "## Or keep the dataset untouched",
        "",
        "A merged view: a tree of symlinks to the dataset (GNU `cp -as`: one link per file, no data copied) with",
        f"these files in place of their links; then convert the merged folder with `drivepose convert {fmt}`:",
        "",
        f"    {merged_view}",
        "",
    ]
    write_text(path, "\n".join(lines))
    return path


__all__ = ["README", "add_readme_note", "dataset_root", "overlay_commands", "write_overlay_readme"]
