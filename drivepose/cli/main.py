"""`drivepose` entry point.

Subcommands live in sibling modules and are imported only when invoked, so `drivepose --help` imports neither
torch, open3d nor pycolmap. Error handling (the house rule):
- `DriveposeError` -> one line `error: what (where); fix: ...` on stderr, exit 1;
- usage errors -> click's message, exit 2;
- anything else -> a short message and the path of a log file holding the traceback, exit 1 (`--debug` shows it).
Under `--json` each of them is instead one JSON document on stdout, with the same exit code:
`{"error": {"type", "message", "where", "fix"}}` (plus `log`, the traceback's file, for an unexpected error).

Progress goes to stderr: bars in a terminal, plain lines otherwise; `-q` silences it, `-v` prints every update.
"""
from __future__ import annotations

import importlib
import importlib.util
import json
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
              "Optimize, score and rank pose sets; select the best per subsequence."),
    "demo": ("drivepose.cli.demo", "demo",
             "The quickstart in one command: synthetic scene, every optimizer, bench, leaderboard and plots."),
    "export": ("drivepose.cli.export", "export",
               "Write a pose set to the dataset's own files, nerfstudio, COLMAP, TUM or KITTI."),
    "plot": ("drivepose.cli.plot", "plot",
             "PNGs of LiDAR points projected into camera images under each pose set (calibration check)."),
    "view": ("drivepose.cli.view", "view",
             "A Rerun recording of the drive under each pose set: LiDAR clouds, camera frusta, images, boxes."),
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
@click.option("-q", "--quiet", is_flag=True,
              help="No progress and no messages: only warnings, errors and the command's result.")
@click.option("-v", "--verbose", is_flag=True,
              help="A plain progress line for every update (no bars, no throttling), e.g. for a log file.")
@click.pass_context
def cli(ctx: click.Context, debug: bool, quiet: bool, verbose: bool) -> None:
    """drivepose: refine and benchmark the poses and calibration of driving datasets.

    Progress goes to stderr: bars in a terminal, otherwise a plain line per task every few seconds (task, i/n,
    loss, elapsed time, time left). Every command's --json prints one JSON document on stdout, errors included."""
    from drivepose.progress import NORMAL, QUIET, VERBOSE, set_verbosity

    if quiet and verbose:
        raise click.UsageError("-q/--quiet and -v/--verbose exclude each other")
    ctx.ensure_object(dict)
    ctx.obj["debug"] = debug
    ctx.obj["verbosity"] = QUIET if quiet else VERBOSE if verbose else NORMAL
    set_verbosity(ctx.obj["verbosity"])


def _log_dir() -> Path:
    return Path(os.environ.get("DRIVEPOSE_LOG_DIR", Path(tempfile.gettempdir()) / "drivepose-logs"))


def _wants_json(args: list[str]) -> bool:
    """Whether the command line asks for `--json` (before a `--` that ends the options)."""
    options = args[:args.index("--")] if "--" in args else args
    return "--json" in options


def _print_json_error(type_name: str, message: str, where: str | None, fix: str | None, **extra: str) -> None:
    document = {"error": {"type": type_name, "message": message, "where": where, "fix": fix, **extra}}
    click.echo(json.dumps(document, indent=2))


def _usage_error_parts(e: click.ClickException) -> tuple[str | None, str | None]:
    """(where, fix) of a click error: the command (and option) it is about, and the command's help."""
    ctx = getattr(e, "ctx", None)
    command = ctx.command_path if ctx is not None else "drivepose"
    hint = getattr(e, "param_hint", None) or (getattr(e, "param", None) and e.param.get_error_hint(ctx))
    if isinstance(hint, (list, tuple)):
        hint = " / ".join(hint)
    hint = hint.replace("'", "") if isinstance(hint, str) else None
    where = f"{command} {hint}" if hint else command
    return where, f"see `{command} --help`"


def _write_traceback_log() -> Path:
    log_dir = _log_dir()
    log_dir.mkdir(parents=True, exist_ok=True)
    log = log_dir / f"drivepose-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.log"
    log.write_text(traceback.format_exc())
    return log


def _raised_at(e: BaseException) -> str | None:
    """`file:line in function` of the innermost frame that raised `e`."""
    frames = traceback.extract_tb(e.__traceback__)
    return f"{frames[-1].filename}:{frames[-1].lineno} in {frames[-1].name}" if frames else None


def main(argv: list[str] | None = None) -> int:
    from drivepose.errors import DriveposeError
    from drivepose.progress import NORMAL, set_verbosity

    args = list(argv if argv is not None else sys.argv[1:])
    debug = "--debug" in args
    as_json = _wants_json(args)
    try:
        cli.main(args=args, prog_name="drivepose", standalone_mode=False)
        return 0
    except DriveposeError as e:
        if as_json:
            _print_json_error(type(e).__name__, e.what, e.where, e.fix)
        else:
            click.echo(f"error: {e.one_line()}", err=True)
        return 1
    except click.exceptions.Abort:
        return _interrupted(as_json, "Abort", "aborted")
    except click.ClickException as e:
        if as_json:
            _print_json_error(type(e).__name__, e.format_message(), *_usage_error_parts(e))
        else:
            e.show()
        return e.exit_code
    except click.exceptions.Exit as e:
        return e.exit_code
    except KeyboardInterrupt:
        return _interrupted(as_json, "KeyboardInterrupt", "interrupted; rerun the same command to resume")
    except Exception as e:  # noqa: BLE001 - the last line of defence: log, don't dump a traceback on users
        if debug:
            traceback.print_exc()
        log = _write_traceback_log()
        if as_json:
            _print_json_error(type(e).__name__, str(e), _raised_at(e),
                              "run with --debug to show the traceback; please report it", log=str(log))
        else:
            click.echo(f"unexpected error: {type(e).__name__}: {e}\n  traceback: {log}\n  "
                       f"(run with --debug to show it; please report it)", err=True)
        return 1
    finally:
        set_verbosity(NORMAL)


def _interrupted(as_json: bool, type_name: str, message: str) -> int:
    if as_json:
        _print_json_error(type_name, message, None, "rerun the same command to resume")
    else:
        click.echo(message, err=True)
    return 130


if __name__ == "__main__":
    sys.exit(main())


def entry() -> None:
    """Console-script entry point."""
    sys.exit(main())
