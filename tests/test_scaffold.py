"""`drivepose plugins new KIND NAME --out DIR`: the package it writes, and that package used as a user would.

The end-to-end test installs the three generated packages with `pip install -e` into a fresh virtual environment
layered on this one (a .pth file adds this environment's site-packages, so drivepose, pytest and hatchling are
found without a download, and this environment is left untouched). It then lists them with
`drivepose plugins list`, runs each package's own tests, uninstalls them and lists again.
"""
from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import sysconfig
import tomllib
import venv
from pathlib import Path

import pytest

from drivepose.cli.main import main
from drivepose.errors import DriveposeError
from drivepose.scaffold import FILES, PluginNames, new_plugin, render

KINDS = ("optimizer", "metric", "adapter")
GROUPS = {"optimizer": "drivepose.optimizers", "metric": "drivepose.metrics", "adapter": "drivepose.adapters"}


def plugin_name(kind: str) -> str:
    return f"scaffold-{kind}"


def make(kind: str, root: Path, capsys) -> dict:
    assert main(["plugins", "new", kind, plugin_name(kind), "--out", str(root / kind), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def plugin_env(packages: dict[str, Path] | None = None) -> dict[str, str]:
    """The environment for subprocesses; with `packages` (kind -> package folder), the plugins are found through
    DRIVEPOSE_PLUGINS and PYTHONPATH instead of an installation."""
    env = {k: v for k, v in os.environ.items() if k != "DRIVEPOSE_PLUGINS"}
    env["DRIVEPOSE_PROGRESS"] = "never"
    if packages:
        entries = []
        for kind in packages:
            names = PluginNames.of(kind, plugin_name(kind))
            entries.append(f"{kind}:{names.name}={names.package}.plugin:{names.class_name}")
        env["DRIVEPOSE_PLUGINS"] = ";".join(entries)
        env["PYTHONPATH"] = os.pathsep.join([*map(str, packages.values()), env.get("PYTHONPATH", "")]).rstrip(
            os.pathsep)
    return env


def run_generated_tests(python: str, folders: list[Path], env: dict[str, str], cwd: Path) -> None:
    # importlib mode: the three packages each have a tests/test_plugin.py
    proc = subprocess.run([python, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--import-mode=importlib",
                           "--rootdir", str(cwd), *map(str, folders)], capture_output=True, text=True, env=env,
                          cwd=cwd, timeout=120)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    assert "10 passed" in proc.stdout, proc.stdout[-1000:]


@pytest.mark.parametrize("kind", KINDS)
def test_the_package_has_its_entry_point_config_implementation_readme_and_test(kind, tmp_path, capsys):
    doc = make(kind, tmp_path, capsys)
    root = tmp_path / kind
    names = PluginNames.of(kind, plugin_name(kind))
    assert doc["entry_point"] == {"group": GROUPS[kind], "name": plugin_name(kind),
                                  "value": f"{names.package}.plugin:{names.class_name}"}
    assert sorted(Path(f).relative_to(root).as_posix() for f in doc["files"]) == sorted(
        t.format(package=names.package) for t in FILES.values())
    project = tomllib.loads((root / "pyproject.toml").read_text())
    assert project["build-system"]["build-backend"] == "hatchling.build"
    assert project["project"]["name"] == names.distribution
    assert project["project"]["entry-points"][GROUPS[kind]] == {plugin_name(kind): doc["entry_point"]["value"]}
    assert project["tool"]["hatch"]["build"]["targets"]["wheel"]["packages"] == [names.package]
    source = (root / names.package / "plugin.py").read_text()
    compile(source, "plugin.py", "exec")
    assert "from __future__ import annotations" not in source.splitlines()  # `--set` reads the real field types
    assert f"class {names.config_class}:" in source and "  # " in source  # help comments on the fields
    test = (root / "tests" / "test_plugin.py").read_text()
    compile(test, "test_plugin.py", "exec")
    assert "from drivepose.testing import" in test and f"check_registered(\"{kind}\"" in test
    readme = (root / "README.md").read_text()
    assert "pip install -e" in readme and plugin_name(kind) in readme and "{{" not in readme + source + test


def test_the_generated_packages_pass_their_tests_through_drivepose_plugins(tmp_path, capsys):
    for kind in KINDS:
        make(kind, tmp_path, capsys)
    packages = {kind: tmp_path / kind for kind in KINDS}
    run_generated_tests(sys.executable, list(packages.values()), plugin_env(packages), tmp_path)


def test_errors_name_the_problem_and_write_nothing(tmp_path, capsys, monkeypatch):
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "file.txt").write_text("x")
    cases = [
        (["metric", "good", "--out", str(tmp_path / "taken")], "the output exists and is not an empty folder"),
        (["metric", "Bad Name", "--out", str(tmp_path / "a")], "is not lowercase letters and digits"),
        (["metric", "metrics", "--out", str(tmp_path / "b")], "gives the import package 'drivepose_metrics'"),
    ]
    for argv, message in cases:
        assert main(["plugins", "new", *argv]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and message in err[0] and "; fix: " in err[0]
    monkeypatch.setenv("DRIVEPOSE_PLUGINS", "metric:busy=somewhere.module:Busy")
    assert main(["plugins", "new", "metric", "busy", "--out", str(tmp_path / "c")]) == 1
    assert "already provided by DRIVEPOSE_PLUGINS" in capsys.readouterr().err
    assert main(["plugins", "new", "sensor", "x", "--out", str(tmp_path / "d")]) == 2  # a usage error
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]


def test_a_failure_while_writing_leaves_no_folder(tmp_path, monkeypatch):
    import drivepose.scaffold as scaffold

    calls = []

    def failing_write(path, text):
        calls.append(path)
        if len(calls) == 3:
            raise OSError(28, "No space left on device")
        return original(path, text)

    original = scaffold.write_text
    monkeypatch.setattr(scaffold, "write_text", failing_write)
    with pytest.raises(OSError):
        new_plugin("optimizer", "halfway", tmp_path / "pkg")
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "empty").mkdir()
    monkeypatch.setattr(scaffold, "write_text", original)
    names, files = new_plugin("optimizer", "into-empty", tmp_path / "empty")  # an empty folder is fine
    assert names.class_name == "IntoEmptyOptimizer" and all(f.is_file() for f in files)


def test_render_refuses_a_placeholder_without_a_value():
    assert render("{{a}}-{{a}}", {"a": "x"}, "t") == "x-x"
    with pytest.raises(DriveposeError, match=r"\['b'\]"):
        render("{{a}} {{b}}", {"a": "x"}, "t")


def _layered_environment(root: Path) -> str:
    """A virtual environment at `root` that also sees this one's packages; returns its python."""
    try:
        venv.EnvBuilder(with_pip=False).create(root)
    except (OSError, subprocess.CalledProcessError) as e:
        pytest.skip(f"cannot create a virtual environment here ({e})")
    paths = sysconfig.get_paths(vars={"base": str(root), "platbase": str(root)})
    parent = sysconfig.get_paths()["purelib"]
    Path(paths["purelib"]).mkdir(parents=True, exist_ok=True)
    Path(paths["purelib"], "_drivepose_parent.pth").write_text(f"import site; site.addsitedir({parent!r})\n")
    return str(Path(paths["scripts"]) / Path(sys.executable).name)


def _plugin_names(python: str, env: dict[str, str]) -> dict[str, str]:
    """name -> distribution of every plugin `drivepose plugins list --json` shows."""
    proc = subprocess.run([python, "-m", "drivepose.cli.main", "plugins", "list", "--json"], capture_output=True,
                          text=True, env=env, timeout=60)
    assert proc.returncode == 0, proc.stderr
    return {p["name"]: p["distribution"] for p in json.loads(proc.stdout)}


@pytest.mark.slow
def test_the_scaffold_installs_with_pip_appears_in_the_list_and_passes_its_own_tests(tmp_path, capsys):
    for module in ("pip", "hatchling"):
        if importlib.util.find_spec(module) is None:
            pytest.skip(f"{module} is not installed: `pip install -e` of the scaffold cannot run here")
    packages = {kind: tmp_path / kind for kind in KINDS}
    for kind in KINDS:
        make(kind, tmp_path, capsys)
    python = _layered_environment(tmp_path / "env")
    env = plugin_env()
    pip = [python, "-m", "pip", "--disable-pip-version-check", "--no-cache-dir"]
    editable = [arg for folder in packages.values() for arg in ("-e", str(folder))]
    proc = subprocess.run([*pip, "install", "--no-deps", "--no-build-isolation", "--no-index", "-q", *editable],
                          capture_output=True, text=True, env=env, timeout=180)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    distributions = {PluginNames.of(k, plugin_name(k)).distribution for k in KINDS}
    listed = _plugin_names(python, env)
    assert {listed.get(plugin_name(k)) for k in KINDS} == distributions, listed
    run_generated_tests(python, list(packages.values()), env, tmp_path)
    proc = subprocess.run([*pip, "uninstall", "-y", "-q", *sorted(distributions)], capture_output=True, text=True,
                          env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert not {plugin_name(k) for k in KINDS} & set(_plugin_names(python, env))
