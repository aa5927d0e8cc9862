"""What the benchmark entry points share: their results files, the drivepose CLI in a subprocess, cached synthetic
scenes, pose sets derived from ground truth, and every optimizer override the benchmarks pass (`OPTIMIZER_BUDGETS`).

A results file is one JSON document per entry point, `{"benchmark": name, "entries": [...]}`; each entry records
where and how it was measured and what it measured:
`{"date", "machine", "drivepose": {"commit", "dirty"}, "command", "config", "numbers"[, "note"]}`. Its `config` is
its key: an entry point skips a configuration the file already holds, and a rerun of it replaces that entry.
"""
from __future__ import annotations

import contextlib
import json
import os
import shlex
import subprocess
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, Iterable

BENCHMARKS = Path(__file__).resolve().parent
ROOT = BENCHMARKS.parent
RESULTS = BENCHMARKS / "results"
WORK = BENCHMARKS / "work"  # scenes, optimizer runs, bench outputs (gitignored)
PRODUCT_PATHS = ("drivepose", "adapters", "optimizers", "metrics", "pyproject.toml")  # what "dirty" looks at

# Every optimizer override the benchmarks pass, by budget. `default` runs each optimizer's own defaults: the
# results tables are measured with it. `short` is a smoke budget to try an entry point on the `tiny` preset in a
# minute or two; its numbers say nothing about accuracy.
OPTIMIZER_BUDGETS: dict[str, dict[str, list[str]]] = {
    "default": {},
    "short": {
        "moisst": ["calibration.iterations=30", "trajectory.iterations=10", "trajectory.iterations_cold=30",
                   "calibration.camera_rays=512", "calibration.lidar_rays=256", "trajectory.camera_rays=256",
                   "trajectory.lidar_rays=256", "photometric.iterations=20", "photometric.points=3000",
                   "acceptance.points=3000", "execution.checkpoint_every=0"],
        "soac": ["calibration.iterations=30", "trajectory.iterations=10", "trajectory.iterations_cold=30",
                 "calibration.camera_rays=512", "calibration.lidar_rays=256", "trajectory.camera_rays=256",
                 "trajectory.lidar_rays=256", "photometric.iterations=20", "photometric.points=3000",
                 "acceptance.points=3000", "execution.checkpoint_every=0"],
        "nerfacto": ["iterations=30", "camera_rays=512", "execution.checkpoint_every=0"],
        "kiss-icp": [],
    },
}


def optimizer_overrides(budget: str, method: str) -> list[str]:
    """The `key=value` overrides of `method` in budget `budget` (none for a method the table does not name)."""
    if budget not in OPTIMIZER_BUDGETS:
        raise SystemExit(f"unknown budget {budget!r}: use one of {', '.join(OPTIMIZER_BUDGETS)}")
    return list(OPTIMIZER_BUDGETS[budget].get(method, []))


# --- where and how a number was measured --------------------------------------------------------------------------
def pose_set_name(prefix: str, config: dict[str, Any]) -> str:
    """The pose set a benchmark configuration writes: `prefix-` and the configuration's content hash."""
    from drivepose.hashing import content_hash

    return f"{prefix}-{content_hash(config, length=10)}"


def utc_now() -> str:
    return time.strftime("%Y-%m-%dT%H:%MZ", time.gmtime())


def _cpu_model() -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or None


def machine() -> dict[str, Any]:
    """CPU model, usable cores, torch's thread count (what an optimizer subprocess gets too), GPU name if any."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    info: dict[str, Any] = {"cpu": _cpu_model(), "cores": cores, "torch_threads": None, "gpu": None}
    try:
        import torch

        info["torch_threads"] = torch.get_num_threads()
        if torch.cuda.is_available():
            info["gpu"] = torch.cuda.get_device_name(0)
    except ImportError:
        pass
    return info


def drivepose_commit() -> dict[str, Any]:
    """The checkout's commit, and whether the product's code (`PRODUCT_PATHS`) differs from it."""
    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no", "--", *PRODUCT_PATHS) if commit else None
    # A copy of the tree without its .git (a device machine) is told its commit by DRIVEPOSE_COMMIT.
    commit = commit or os.environ.get("DRIVEPOSE_COMMIT") or "unknown"
    return {"commit": commit, "dirty": None if status is None else bool(status)}


def command_line(argv: list[str] | None = None) -> str:
    """This process's command line, with paths inside the checkout relative to it."""
    def short(arg: str) -> str:
        path = Path(arg)
        if path.is_absolute() and path.is_relative_to(ROOT):
            return str(path.relative_to(ROOT))
        return arg

    python = short(sys.executable) if Path(sys.executable).is_relative_to(ROOT) else "python"
    return shlex.join([python, short(sys.argv[0]), *(sys.argv[1:] if argv is None else argv)])


# --- the results file ---------------------------------------------------------------------------------------------
class Results:
    """One entry point's results file, read at creation and rewritten atomically (`drivepose.atomic`) on each change,
    under a lock and merged with what other processes wrote to it meanwhile."""

    def __init__(self, path: Path, benchmark: str):
        self.path = Path(path)
        self.benchmark = benchmark
        self.entries: list[dict[str, Any]] = self._read()
        self._mine: set[str] = set()  # configs of the entries this process put

    def find(self, config: dict[str, Any]) -> dict[str, Any] | None:
        key = _canonical(config)
        return next((e for e in self.entries if _canonical(e["config"]) == key), None)

    def put(self, config: dict[str, Any], numbers: dict[str, Any], note: str | None = None,
            **measured: Any) -> dict[str, Any]:
        """Record a measurement taken now by this process (or, for imported ones, `date`, `machine`, `drivepose`,
        `command` given as keywords); an entry with the same config is replaced."""
        entry = {"date": measured.get("date") or utc_now(), "machine": measured.get("machine") or machine(),
                 "drivepose": measured.get("drivepose") or drivepose_commit(),
                 "command": measured.get("command") or command_line(), "config": config, "numbers": numbers}
        if note:
            entry["note"] = note
        key = _canonical(config)
        with self._locked():
            # Another process may have written entries since this one read the file (two benchmarks sharing a
            # results file): the file's entries are kept (the newest measurement of a config is the last one
            # written), this one replaces its config's, and those this process put that the file lacks are added.
            self._mine.add(key)
            mine = {k: e for e in self.entries if (k := _canonical(e["config"])) in self._mine and k != key}
            mine[key] = entry
            merged = []
            for e in self._read():
                k = _canonical(e["config"])
                merged.append(entry if k == key else e)
                mine.pop(k, None)
            self.entries = merged + list(mine.values())
            self.write()
        return entry

    @contextlib.contextmanager
    def _locked(self):
        """An exclusive lock on the results file (a `.lock` file beside it) while it is read and rewritten."""
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path.with_name(self.path.name + ".lock"), "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            yield

    def _read(self) -> list[dict[str, Any]]:
        if not self.path.exists():
            return []
        doc = json.loads(self.path.read_text())
        if doc.get("benchmark") != self.benchmark:
            raise SystemExit(f"{self.path} holds results of {doc.get('benchmark')!r}, not {self.benchmark!r}")
        return doc["entries"]

    def measured(self, config: dict[str, Any], measure: Any, rerun: bool = False) -> dict[str, Any]:
        """The entry of `config`: the stored one, or (none stored, `rerun`, or a stored failure) a new one with
        `measure()`'s numbers; a `CommandFailed` is recorded as `{"status": "failed", "failure": message}`."""
        entry = self.find(config)
        if entry is None or rerun or entry["numbers"].get("status") == "failed":
            try:
                numbers = measure()
            except CommandFailed as e:
                numbers = {"status": "failed", "failure": e.message}
            entry = self.put(config, numbers)
        return entry

    def write(self) -> None:
        from drivepose.atomic import write_text

        doc = {"benchmark": self.benchmark, "entries": self.entries}
        write_text(self.path, _dumps(_rounded(doc)) + "\n")


def _canonical(config: dict[str, Any]) -> str:
    return json.dumps(config, sort_keys=True)


def _dumps(x: Any, indent: str = "") -> str:
    """JSON with one line per value that fits in 110 characters, so a results file reads like a table."""
    flat = json.dumps(x, allow_nan=False, ensure_ascii=False)
    if len(indent) + len(flat) <= 110 or not isinstance(x, (dict, list)) or not x:
        return flat
    inner = indent + " "
    if isinstance(x, dict):
        items = [f"{inner}{json.dumps(k)}: {_dumps(v, inner)}" for k, v in x.items()]
        return "{\n" + ",\n".join(items) + f"\n{indent}}}"
    return "[\n" + ",\n".join(f"{inner}{_dumps(v, inner)}" for v in x) + f"\n{indent}]"


def _rounded(x: Any, digits: int = 6) -> Any:
    """Floats to 6 decimals and `digits` significant digits: results files hold summaries, not round-off."""
    if isinstance(x, float):
        return float(f"{round(x, 6):.{digits}g}")
    if isinstance(x, dict):
        return {k: _rounded(v, digits) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_rounded(v, digits) for v in x]
    return x


# --- the drivepose CLI --------------------------------------------------------------------------------------------
class CommandFailed(RuntimeError):
    """A drivepose command exited non-zero; `message` is its last error line."""

    def __init__(self, args: list[str], code: int, message: str):
        self.message = message
        super().__init__(f"drivepose {' '.join(args[:1])} exited {code}: {message}")


class Run:
    """What a finished drivepose subprocess gave: its JSON document and what it cost."""

    def __init__(self, doc: Any, wall_s: float, cpu_s: float, peak_rss_mb: float):
        self.doc, self.wall_s, self.cpu_s, self.peak_rss_mb = doc, wall_s, cpu_s, peak_rss_mb


def drivepose(args: list[str], env: dict[str, str] | None = None) -> Run:
    """`drivepose ARGS --json` in a subprocess (the checkout's CLI module, so it runs uninstalled as well): its
    stderr passes through, its stdout is the JSON document returned. `cpu_s` counts the whole process tree,
    `peak_rss_mb` is the largest process of that tree. Raises `CommandFailed`."""
    command = [sys.executable, "-m", "drivepose.cli.main", *args, "--json"]
    started = time.perf_counter()
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, encoding="utf-8",
                            errors="replace", env={**os.environ, **(env or {})})
    tail: deque[str] = deque(maxlen=20)
    relay = threading.Thread(target=_relay_stderr, args=(proc.stderr, tail), daemon=True)
    relay.start()
    out = proc.stdout.read()
    relay.join()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = code = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - started
    if code != 0:
        raise CommandFailed(args, code, _json_error(out) or _last_line(tail) or "no message")
    return Run(json.loads(out), wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024.0)


def _json_error(out: str) -> str | None:
    """The error a `--json` command printed on stdout, as `message (where); fix`."""
    try:
        error = json.loads(out)["error"]
    except (ValueError, KeyError, TypeError):
        return None
    parts = [error.get("message") or ""]
    if error.get("where"):
        parts.append(f"({error['where']})")
    text = " ".join(p for p in parts if p)
    return f"{text}; {error['fix']}" if error.get("fix") else text or None


def _last_line(tail: deque[str]) -> str | None:
    lines = [line.strip() for line in tail if line.strip()]
    return lines[-1] if lines else None


def _relay_stderr(stream: Any, tail: deque[str]) -> None:
    """Copy the child's stderr to ours, keeping its last lines; never stop draining it (a full pipe would block
    the child)."""
    for line in stream:
        tail.append(line)
        try:
            sys.stderr.write(line)
            sys.stderr.flush()
        except (OSError, ValueError):
            pass


# --- scenes and pose sets -----------------------------------------------------------------------------------------
def synthetic_scene(work: Path, preset: str, seed: int, options: dict[str, Any] | None = None,
                    label: str | None = None) -> Path:
    """The synthetic scene of `preset`, `seed` and adapter `options`, converted once by `drivepose convert
    synthetic` into `work/scenes/`, then reused. Its directory is named after the options, or `label` where they
    are too many for one file name."""
    options = dict(sorted((options or {}).items()))
    name = f"{preset}-seed{seed}" + (f"-{label}" if label else "".join(
        f"-{k}{v:g}" if isinstance(v, float) else f"-{k}{v}" for k, v in options.items()))
    path = Path(work).resolve() / "scenes" / name
    if not (path / "scene.json").is_file():
        sets = [a for k, v in options.items() for a in ("--set", f"{k}={v}")]
        drivepose(["convert", "synthetic", "--out", str(path), "--overwrite", "--preset", preset,
                   "--seed", str(seed), *sets])
    return path


def derived_pose_set(reference: Any, name: str, draw: int, sensors: Iterable[str] = (),
                     extrinsic: tuple[float, float] | None = None, jitter: tuple[float, float] | None = None,
                     drift: tuple[float, float] | None = None) -> Any:
    """`reference` with every extrinsic of `sensors` off by exactly `extrinsic` (deg, m), every rig pose off by
    exactly `jitter` (deg, m), each in its own random direction, and a smooth drift of the trajectory of amplitude
    `drift` (deg, m): per axis a sine of 0.5 to 1.5 periods over the drive with a random phase, a slowly varying
    error such as odometry leaves. The directions depend on `draw` only, so the same draw at another magnitude
    moves along the same directions."""
    import numpy as np

    from drivepose.geometry import se3

    rng = np.random.default_rng([draw, 17])
    out = reference.copy(name=name, method="benchmark perturbation", draw=draw)
    for sensor in sensors:
        delta = se3.random_perturbation(rng, *extrinsic) if extrinsic else np.eye(4)
        out.extrinsics[sensor] = out.extrinsics[sensor] @ delta
    if jitter:
        T = out.trajectory.T_world_from_x
        for i in range(len(T)):
            T[i] = T[i] @ se3.random_perturbation(rng, *jitter)
    if drift:
        t = out.trajectory.timestamps_ns.astype(float)
        phase = (t - t[0]) / max(t[-1] - t[0], 1.0)  # 0 .. 1 over the drive
        periods, offsets = rng.uniform(0.5, 1.5, 6), rng.uniform(0, 2 * np.pi, 6)
        wave = np.sin(2 * np.pi * periods[None] * phase[:, None] + offsets[None]) / np.sqrt(3)  # |axis vector| ~ 1
        T = out.trajectory.T_world_from_x
        for i in range(len(T)):
            T[i] = T[i] @ se3.from_rotvec_translation(np.deg2rad(drift[0]) * wave[i, :3], drift[1] * wave[i, 3:])
    return out
