"""Plain progress lines when stderr is not a terminal: their content, their throttling (a fake clock), `-q` and `-v`,
and `drivepose optimize ... 2>log` end to end."""
from __future__ import annotations

import io
import os
import re
import subprocess
import sys

import pytest

from drivepose.progress import NORMAL, QUIET, VERBOSE, PlainProgress, RichProgress, set_verbosity

LINE = re.compile(r"^(?P<stage>.+): (?P<i>\d+)/(?P<n>\d+) \(\d+%\)(?P<fields>.*) elapsed (?P<elapsed>\d+:\d\d:\d\d)"
                  r" eta (?P<eta>\d+:\d\d:\d\d)$")


class FakeClock:
    def __init__(self):
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def plain(interval_s: float = 5.0) -> tuple[PlainProgress, FakeClock, io.StringIO]:
    clock, stream = FakeClock(), io.StringIO()
    return PlainProgress(interval_s=interval_s, clock=clock, stream=stream), clock, stream


def test_one_line_per_interval_plus_the_first_and_the_last():
    progress, clock, stream = plain()
    with progress.task("moisst calibration", total=80) as task:
        for _ in range(80):  # one iteration every 0.25 s: 20 s in all
            clock.now += 0.25
            task.advance(1, loss=0.5)
    lines = stream.getvalue().splitlines()
    assert lines[0] == "moisst calibration: started (0/80)"
    assert lines[-1] == "moisst calibration: done 80/80 in 0:00:20 loss=0.5"
    middle = [LINE.match(line) for line in lines[1:-1]]
    assert len(middle) == 4 and all(middle)  # at 5, 10, 15 and 20 s
    assert [m["i"] for m in middle] == ["20", "40", "60", "80"] and middle[0]["stage"] == "moisst calibration"
    assert [m["elapsed"] for m in middle] == ["0:00:05", "0:00:10", "0:00:15", "0:00:20"]
    assert [m["eta"] for m in middle] == ["0:00:15", "0:00:10", "0:00:05", "0:00:00"]
    assert middle[0]["fields"] == " loss=0.5"


def test_updates_without_advancing_count_towards_the_throttle_and_tasks_are_throttled_apart():
    progress, clock, stream = plain()
    with progress.task("a", total=10) as a, progress.task("b", total=None) as b:
        clock.now += 6
        a.update(loss=0.25)
        b.update(psnr=20.0)
        clock.now += 1
        a.update(loss=0.2)  # 1 s after its last line: throttled
    lines = stream.getvalue().splitlines()
    assert "a: 0/10 (0%) loss=0.25 elapsed 0:00:06" in lines
    assert "b: 0 psnr=20 elapsed 0:00:06" in lines
    assert not any("loss=0.2 elapsed" in line for line in lines)
    assert lines[-2:] == ["b: done in 0:00:07 psnr=20", "a: done 0/10 in 0:00:07 loss=0.2"]


def test_the_time_left_ignores_the_jump_of_a_resumed_run():
    progress, clock, stream = plain(interval_s=0.0)
    with progress.task("trajectory", total=1000) as task:
        task.advance(900)  # resumed from a checkpoint at iteration 900
        for _ in range(10):
            clock.now += 1.0
            task.advance(1)
    last = LINE.match(stream.getvalue().splitlines()[-2])
    assert last["i"] == "910" and last["eta"] == "0:01:30"  # 90 left at 1 per second, not 910 in 10 s


def test_a_failing_task_says_where_it_stopped():
    progress, clock, stream = plain()
    with pytest.raises(RuntimeError), progress.task("rendering", total=4) as task:
        task.advance(3)
        clock.now += 2
        raise RuntimeError("boom")
    assert stream.getvalue().splitlines()[-1] == "rendering: stopped at 3/4 in 0:00:02"


@pytest.fixture
def verbosity():
    yield set_verbosity
    set_verbosity(NORMAL)


def test_quiet_drops_progress_and_messages_but_not_warnings(verbosity, capsys):
    verbosity(QUIET)
    progress = RichProgress(enabled=False)
    with progress.task("rendering", total=2) as task:
        task.advance(2)
    progress.log("synthetic: build 1.6 s")
    progress.log("warning: a camera has no images")
    assert capsys.readouterr().err == "warning: a camera has no images\n"


def test_verbose_prints_every_update_even_in_a_terminal(verbosity, capsys):
    verbosity(VERBOSE)
    progress = RichProgress(enabled=True)
    with progress.task("rendering", total=3) as task:
        for _ in range(3):
            task.advance(1)
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 5 and [LINE.match(line)["i"] for line in err[1:4]] == ["1", "2", "3"]


def run_optimize(scene, log_path, *global_options, env=None):
    """`drivepose [options] optimize SCENE --method kiss-icp 2>log_path` (stderr a file, not a terminal)."""
    environment = {**os.environ, "DRIVEPOSE_PROGRESS": "auto", **(env or {})}
    with open(log_path, "w") as log:
        proc = subprocess.run([sys.executable, "-m", "drivepose.cli.main", *global_options, "optimize", str(scene),
                               "--method", "kiss-icp"], stdout=subprocess.PIPE, stderr=log, text=True,
                              env=environment, timeout=120)
    assert proc.returncode == 0, log_path.read_text()
    return proc.stdout, log_path.read_text().splitlines()


def test_optimize_writes_progress_lines_to_a_log_file(tiny_scene, tmp_path):
    stdout, lines = run_optimize(tiny_scene, tmp_path / "log", env={"DRIVEPOSE_PROGRESS_INTERVAL_S": "0"})
    assert "wrote pose set 'kiss-icp'" in stdout
    matches = [m for m in map(LINE.match, lines) if m]
    assert matches and all(m["stage"].startswith("KISS-ICP lidar_top") for m in matches)
    assert any(line.endswith("started (0/9)") for line in lines)
    assert any(re.search(r": done (\d+)/\1 in \d+:\d\d:\d\d$", line) for line in lines)
    assert not any("\x1b" in line or "━" in line for line in lines)  # no bars, no terminal control codes


def test_quiet_optimize_logs_no_progress_and_keeps_the_summary(tiny_scene, tmp_path):
    stdout, lines = run_optimize(tiny_scene, tmp_path / "log", "-q")
    assert "wrote pose set 'kiss-icp'" in stdout
    assert lines == []
