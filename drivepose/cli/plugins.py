"""`drivepose plugins list [--kind KIND] [--json]`, `drivepose plugins show KIND NAME [--json]` and
`drivepose plugins new KIND NAME --out DIR [--json]`.

`list` reads entry-point metadata only (imports no plugin); `show` loads the plugin and describes its Config;
`new` writes a plugin package to start from (`drivepose.scaffold`).
"""
from __future__ import annotations

from pathlib import Path

import click

from .common import emit_json

KIND_CHOICE = click.Choice(["adapter", "optimizer", "metric"])


@click.group()
def plugins() -> None:
    """List and inspect adapter, optimizer and metric plugins."""


@plugins.command("list")
@click.option("--kind", type=KIND_CHOICE, default=None, help="Only plugins of this kind.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document (a list of objects) on stdout.")
def list_command(kind: str | None, as_json: bool) -> None:
    """List installed plugins (and DRIVEPOSE_PLUGINS entries) without importing them."""
    from drivepose.plugins import list_plugins

    infos = list_plugins(kind)
    if as_json:
        emit_json([i.to_dict() for i in infos])
        return
    from rich.console import Console
    from rich.table import Table

    console = Console()
    if not infos:
        console.print(f"no {kind + ' ' if kind else ''}plugins installed")
        return
    table = Table()
    for col in ("name", "kind", "distribution", "version", "target"):
        table.add_column(col)
    for i in infos:
        name = f"[red]{i.name} (conflict)[/red]" if i.conflicts else i.name
        dist = i.distribution if i.source == "entry-point" else f"[yellow]{i.source}: DRIVEPOSE_PLUGINS[/yellow]"
        table.add_row(name, i.kind, dist or "-", i.version or "-", i.target)
    console.print(table)
    conflicted = sorted({(i.kind, i.name) for i in infos if i.conflicts})
    if conflicted:
        err = Console(stderr=True)
        for k, n in conflicted:
            err.print(f"[red]warning:[/red] {k} {n!r} is claimed by several distributions and will not load; "
                      f"uninstall one or choose one with DRIVEPOSE_PLUGINS={k}:{n}=MODULE:ATTR")


def describe_plugin(kind: str, name: str) -> dict:
    """Everything `show` prints, as a JSON-ready dict (loads the plugin)."""
    import importlib.util
    import inspect

    from drivepose.config import describe_config
    from drivepose.plugins import find_plugin, load_plugin

    info = find_plugin(kind, name)
    cls = load_plugin(kind, name, requirements=False)
    requires = {imp: {"extra": extra, "installed": importlib.util.find_spec(imp.split(".")[0]) is not None}
                for imp, extra in (getattr(cls, "requires", None) or {}).items()}
    doc = {**info.to_dict(), "class": f"{cls.__module__}.{cls.__qualname__}", "doc": inspect.getdoc(cls) or "",
           "requires": requires, "config": [f.to_dict() for f in describe_config(cls.Config)],
           "config_doc": inspect.getdoc(cls.Config) if cls.Config.__doc__ and
           not cls.Config.__doc__.startswith(f"{cls.Config.__name__}(") else ""}
    if info.kind == "metric":
        doc.update(unit=cls.unit, higher_is_better=bool(cls.higher_is_better), needs=list(cls.needs))
    return doc


@plugins.command("show")
@click.argument("kind", type=KIND_CHOICE)
@click.argument("name")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document on stdout.")
def show_command(kind: str, name: str, as_json: bool) -> None:
    """Load plugin NAME of KIND and show its description and Config fields with defaults."""
    doc = describe_plugin(kind, name)
    if as_json:
        emit_json(doc)
        return
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    console = Console()
    origin = f"{doc['distribution']} {doc['version']}" if doc["source"] == "entry-point" else "DRIVEPOSE_PLUGINS"
    console.print(f"[bold]{doc['kind']} {doc['name']}[/bold]  {doc['target']}  ({escape(origin)})")
    if doc["doc"]:
        console.print(escape(doc["doc"]))
    if kind == "metric":
        arrow = "higher is better ↑" if doc["higher_is_better"] else "lower is better ↓"
        console.print(f"unit: {doc['unit'] or '(none)'}   {arrow}   needs: {', '.join(doc['needs']) or 'nothing'}")
    for imp, r in doc["requires"].items():
        state = "[green]installed[/green]" if r["installed"] else f"[red]missing[/red] (extra {r['extra']!r})"
        console.print(f"requires {imp}: {state}")
    if doc["config_doc"]:
        console.print(escape(doc["config_doc"]))
    if not doc["config"]:
        console.print("Config: no options")
        return
    table = Table(title="Config (--set KEY=VALUE)")
    for col in ("key", "type", "default", "help"):
        table.add_column(col)
    import json

    for f in doc["config"]:
        default = f["default"] if isinstance(f["default"], str) else json.dumps(f["default"])
        table.add_row(f["name"], escape(f["type"]), escape(default), escape(f["help"] or ""))
    console.print(table)


@plugins.command("new")
@click.argument("kind", type=KIND_CHOICE)
@click.argument("name")
@click.option("--out", required=True, type=click.Path(path_type=Path),
              help="Folder to create: the package's project root (must not exist, or be empty).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON document on stdout.")
def new_command(kind: str, name: str, out: Path, as_json: bool) -> None:
    """Write a package for a new plugin NAME of KIND: pyproject.toml with its entry point, a Config dataclass, a
    small working implementation, a README and a test that uses the conformance kit (drivepose.testing)."""
    from drivepose.scaffold import new_plugin

    names, files = new_plugin(kind, name, out)
    if as_json:
        emit_json({"kind": names.kind, "name": names.name, "package": names.package,
                   "distribution": names.distribution, "entry_point": {
                       "group": names.group, "name": names.name,
                       "value": f"{names.package}.plugin:{names.class_name}"},
                   "path": str(out), "files": [str(f) for f in files]})
        return
    click.echo(f"wrote {out}: {kind} {name!r} ({names.distribution}, class {names.package}.plugin."
               f"{names.class_name})")
    click.echo(f"next: pip install -e '{out}[test]' && drivepose plugins list --kind {kind} && pytest {out}")
