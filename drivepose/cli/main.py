"""`drivepose` entry point.

Subcommands live in sibling modules and are imported only when invoked, so `drivepose --help` imports neither
torch, open3d nor pycolmap. Error handling (the house rule):
- `DriveposeError` -> one line `error: what (where); fix: ...` on stderr, exit 1;
- usage errors -> click's message, exit 2;
- anything else -> a short message and the path of a log file holding the traceback, exit 1 (`--debug` shows it).
"""
from __future__ import annotations

import importlib
import importlib.util
import os
import sys
import tempfile
import time
import traceback
from pathlib import Path

import click

# name -> (module, attribute, one-line help). Help text is here so `--help` needs no import.
COMMANDS: dict[str, tuple[str, str, str]] = {
    "convert": ("drivepose.cli.convert", "convert", "Convert a dataset (or generate a synthetic one) into a scene."),
    "info": ("drivepose.cli.info", "info", "Show a scene's sensors, frames, pose sets and subsequences."),
    "compare": ("drivepose.cli.compare", "compare", "Compare a pose set with a reference: extrinsic error, ATE, RPE."),
    "optimize": ("drivepose.cli.optimize", "optimize", "Refine a scene's poses with an optimizer plugin."),
    "evaluate": ("drivepose.cli.evaluate", "evaluate", "Score pose sets with metric plugins (no ground truth needed)."),
    "bench": ("drivepose.cli.bench", "bench",
              "Optimize, score and rank pose sets; select the best per subsequence by majority vote."),
    "demo": ("drivepose.cli.demo", "demo",
             "The quickstart in one command: synthetic scene, every optimizer, bench, leaderboard and plots."),
    "export": ("drivepose.cli.export", "export",
               "Write a pose set to the dataset's own files, nerfstudio, COLMAP, TUM or KITTI."),
    "plugins": ("drivepose.cli.plugins", "plugins", "List and inspect adapter, optimizer and metric plugins."),
}


class LazyGroup(click.Group):
    def list_commands(self, ctx):
        return sorted(c for c in COMMANDS if _available(c))

    def get_command(self, ctx, name):
        if name not in COMMANDS or not _available(name):
            return None
        module, attr, _ = COMMANDS[name]
        return getattr(importlib.import_module(module), attr)

    def format_commands(self, ctx, formatter):
        rows = [(name, COMMANDS[name][2]) for name in self.list_commands(ctx)]
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)


def _available(name: str) -> bool:
    module = COMMANDS[name][0]
    return importlib.util.find_spec(module) is not None


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="drivepose")
@click.option("--debug", is_flag=True, help="Show full tracebacks of unexpected errors.")
@click.pass_context
def cli(ctx: click.Context, debug: bool) -> None:
    """drivepose: refine and benchmark the poses and calibration of driving datasets."""
    ctx.ensure_object(dict)
    ctx.obj["debug"] = debug


def _log_dir() -> Path:
    return Path(os.environ.get("DRIVEPOSE_LOG_DIR", Path(tempfile.gettempdir()) / "drivepose-logs"))


def main(argv: list[str] | None = None) -> int:
    from drivepose.errors import DriveposeError

    debug = "--debug" in (argv if argv is not None else sys.argv[1:])
    try:
        cli.main(args=argv, prog_name="drivepose", standalone_mode=False)
        return 0
    except DriveposeError as e:
        click.echo(f"error: {e.one_line()}", err=True)
        return 1
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        return 130
    except click.ClickException as e:
        e.show()
        return e.exit_code
    except click.exceptions.Exit as e:
        return e.exit_code
    except KeyboardInterrupt:
        click.echo("interrupted; rerun the same command to resume", err=True)
        return 130
    except Exception as e:  # noqa: BLE001 - the last line of defence: log, don't dump a traceback on users
        if debug:
            traceback.print_exc()
        log_dir = _log_dir()
        log_dir.mkdir(parents=True, exist_ok=True)
        log = log_dir / f"drivepose-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.log"
        log.write_text(traceback.format_exc())
        click.echo(f"unexpected error: {type(e).__name__}: {e}\n  traceback: {log}\n  "
                   f"(run with --debug to show it; please report it)", err=True)
        return 1


if __name__ == "__main__":
    sys.exit(main())


def entry() -> None:
    """Console-script entry point."""
    sys.exit(main())
