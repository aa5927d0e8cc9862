"""Plugin discovery and loading (drivepose.plugins) and `drivepose plugins list|show`."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from drivepose import plugins
from drivepose.cli.main import main
from drivepose.errors import MissingDependencyError, PluginError
from drivepose.plugins import PluginInfo, list_plugins, load_plugin

REPO = Path(__file__).resolve().parents[1]

OPTIMIZER_SOURCE = '''
from dataclasses import dataclass
from typing import ClassVar

class {cls}:
    """A test optimizer."""
    name: ClassVar[str] = "{name}"
    requires: ClassVar[dict] = {requires}

    @dataclass
    class Config:
        steps: int = 3  # number of steps

    def __init__(self, config):
        self.config = config

    def run(self, scene, init, subsequences, workdir, progress):
        raise NotImplementedError
'''


def make_dist(site: Path, name: str, entry_points: dict[str, dict[str, str]], version: str = "1.0",
              requires_dist: tuple[str, ...] = (), extras: tuple[str, ...] = ()) -> Path:
    """A minimal installed distribution (a .dist-info folder) in `site`."""
    d = site / f"{name.replace('-', '_')}-{version}.dist-info"
    d.mkdir(parents=True)
    meta = ["Metadata-Version: 2.1", f"Name: {name}", f"Version: {version}"]
    meta += [f"Provides-Extra: {e}" for e in extras] + [f"Requires-Dist: {r}" for r in requires_dist]
    (d / "METADATA").write_text("\n".join(meta) + "\n")
    lines = []
    for group, eps in entry_points.items():
        lines.append(f"[{group}]")
        lines += [f"{k} = {v}" for k, v in eps.items()]
    (d / "entry_points.txt").write_text("\n".join(lines) + "\n")
    return d


def write_module(site: Path, module: str, source: str) -> None:
    path = site / (module.replace(".", "/") + ".py")
    path.parent.mkdir(parents=True, exist_ok=True)
    for parent in path.relative_to(site).parents:
        if str(parent) != ".":
            (site / parent / "__init__.py").touch()
    path.write_text(textwrap.dedent(source))


@pytest.fixture
def site(tmp_path, monkeypatch):
    """A temporary site directory on sys.path; modules imported from it are forgotten afterwards."""
    site = tmp_path / "site"
    site.mkdir()
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.delenv(plugins.ENV_VAR, raising=False)
    before = set(sys.modules)
    yield site
    for name in set(sys.modules) - before:
        mod = sys.modules.get(name)
        if mod is not None and str(getattr(mod, "__file__", "") or "").startswith(str(site)):
            del sys.modules[name]


def run_cli(*args: str, env: dict[str, str] | None = None, cwd: Path | None = None) -> subprocess.CompletedProcess:
    full_env = {**os.environ, "DRIVEPOSE_PROGRESS": "never", **(env or {})}
    return subprocess.run([sys.executable, "-m", "drivepose.cli.main", *args], capture_output=True, text=True,
                          env=full_env, cwd=cwd or REPO, timeout=60)


# --- discovery ----------------------------------------------------------------------------------------------
def test_discovery_imports_no_plugin_code(tmp_path):
    site = tmp_path / "site"
    make_dist(site, "boomdist", {"drivepose.optimizers": {"boom": "boom_mod:Boom"},
                                 "drivepose.metrics": {"boom_metric": "boom_mod:Metric"}}, version="2.5")
    write_module(site, "boom_mod", "raise RuntimeError('imported during discovery')\n")
    code = textwrap.dedent("""
        import json, sys
        before = set(sys.modules)
        from drivepose.plugins import list_plugins
        infos = list_plugins()
        from drivepose.cli.main import main
        rc = main(["plugins", "list", "--json"])
        new = sorted(set(sys.modules) - before)
        print(json.dumps({"rc": rc, "infos": [i.to_dict() for i in infos], "new": new}), file=sys.stderr)
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "PYTHONPATH": str(site)})
    report = json.loads(proc.stderr.strip().splitlines()[-1])
    assert report["rc"] == 0
    listed = json.loads(proc.stdout)
    boom = [p for p in listed if p["name"] == "boom"]
    assert boom == [{"name": "boom", "kind": "optimizer", "distribution": "boomdist", "version": "2.5",
                     "target": "boom_mod:Boom", "source": "entry-point", "conflicts": []}]
    assert "boom_metric" in [p["name"] for p in report["infos"] if p["kind"] == "metric"]
    forbidden = [m for m in report["new"] if m.split(".")[0] in
                 ("boom_mod", "drivepose_adapters", "drivepose_optimizers", "drivepose_metrics", "torch", "open3d",
                  "pycolmap", "trimesh")]
    assert forbidden == []


def test_help_and_list_do_not_import_heavy_libraries():
    code = textwrap.dedent("""
        import json, sys
        from drivepose.cli.main import main
        rc_help = main(["--help"])
        rc_plugins_help = main(["plugins", "--help"])
        rc_list = main(["plugins", "list"])
        heavy = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "open3d", "pycolmap", "trimesh",
                       "drivepose_adapters", "drivepose_optimizers", "drivepose_metrics", "scipy", "matplotlib"))
        print(json.dumps([rc_help, rc_plugins_help, rc_list, heavy]), file=sys.stderr)
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    rc_help, rc_plugins_help, rc_list, heavy = json.loads(proc.stderr.strip().splitlines()[-1])
    assert (rc_help, rc_plugins_help, rc_list) == (0, 0, 0)
    assert heavy == []
    assert "plugins" in proc.stdout and "optimize" in proc.stdout and "evaluate" in proc.stdout


def test_list_json_cli_subprocess():
    proc = run_cli("plugins", "list", "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)  # exactly one JSON document
    assert isinstance(doc, list) and all(set(d) >= {"name", "kind", "distribution", "version", "target", "source"}
                                         for d in doc)
    synthetic = [d for d in doc if d["name"] == "synthetic" and d["kind"] == "adapter"]
    assert synthetic and synthetic[0]["distribution"] == "drivepose"
    assert synthetic[0]["target"] == "drivepose_adapters.synthetic:SyntheticAdapter"
    proc = run_cli("plugins", "list", "--kind", "adapter", "--json")
    assert {d["kind"] for d in json.loads(proc.stdout)} <= {"adapter"}
    proc = run_cli("plugins", "list", "--kind", "bogus")
    assert proc.returncode == 2


def test_list_plugins_fields_and_kind_filter(site):
    make_dist(site, "demo-dist", {"drivepose.optimizers": {"opt_a": "demo_mod:A"}, "drivepose.metrics":
                                  {"met_b": "demo_mod:B"}}, version="0.4")
    opts = {p.name: p for p in list_plugins("optimizer")}
    assert opts["opt_a"] == PluginInfo("opt_a", "optimizer", "demo-dist", "0.4", "demo_mod:A", "entry-point")
    assert "met_b" not in opts
    assert "met_b" in {p.name for p in list_plugins("metrics")}  # plural accepted
    with pytest.raises(PluginError, match="unknown plugin kind"):
        list_plugins("optimiser")


def test_identical_entry_points_are_deduplicated(monkeypatch):
    monkeypatch.delenv(plugins.ENV_VAR, raising=False)
    records = [("dup", "pkg.mod:Cls", "drivepose", "0.1.0"), ("dup", "pkg.mod:Cls", "drivepose", "0.1.0"),
               ("dup", "pkg.mod:Cls", "Drivepose", "0.1.0")]
    monkeypatch.setattr(plugins, "_entry_point_records", lambda group: records)
    found = [p for p in list_plugins("optimizer") if p.name == "dup"]
    assert len(found) == 1 and not found[0].conflicts


# --- loading errors -----------------------------------------------------------------------------------------
def test_unknown_name_suggests_close_matches(site):
    make_dist(site, "demo-dist", {"drivepose.optimizers": {"shift_x": "demo_mod:A", "moisst_demo": "demo_mod:B"}})
    with pytest.raises(PluginError) as e:
        load_plugin("optimizer", "shfit_x")
    text = str(e.value)
    assert "unknown optimizer 'shfit_x'" in text and "did you mean 'shift_x'" in text
    assert "available:" in text and "moisst_demo" in text and "drivepose.optimizers" in text


def test_loads_class_and_checks_protocol(site):
    write_module(site, "good_mod", OPTIMIZER_SOURCE.format(cls="Good", name="good", requires="{}"))
    write_module(site, "bad_mod", """
        from dataclasses import dataclass
        class NoRun:
            name = "norun"
            @dataclass
            class Config:
                pass
        class PlainConfig:
            name = "plain"
            class Config:
                pass
            def run(self, *a):
                pass
        not_a_class = 3
    """)
    make_dist(site, "demo-dist", {"drivepose.optimizers": {
        "good": "good_mod:Good", "norun": "bad_mod:NoRun", "plain": "bad_mod:PlainConfig",
        "notclass": "bad_mod:not_a_class", "noattr": "bad_mod:Missing", "nomodule": "no_such_module_xyz:Cls"}})
    cls = load_plugin("optimizer", "good")
    assert cls.__name__ == "Good" and cls.Config().steps == 3
    with pytest.raises(PluginError, match="lacks run of the optimizer protocol"):
        load_plugin("optimizer", "norun")
    with pytest.raises(PluginError, match="Config is not a dataclass"):
        load_plugin("optimizer", "plain")
    with pytest.raises(PluginError, match="not a class"):
        load_plugin("optimizer", "notclass")
    with pytest.raises(PluginError, match="has no attribute 'Missing'"):
        load_plugin("optimizer", "noattr")
    with pytest.raises(PluginError, match="module 'no_such_module_xyz' not found") as e:
        load_plugin("optimizer", "nomodule")
    assert not isinstance(e.value, MissingDependencyError)
    assert "reinstall demo-dist" in str(e.value)


def test_import_failure_names_target_and_error(site):
    write_module(site, "broken_mod", "raise RuntimeError('kaput at import')\n")
    make_dist(site, "broken-dist", {"drivepose.metrics": {"broken": "broken_mod:Metric"}})
    with pytest.raises(PluginError) as e:
        load_plugin("metric", "broken")
    text = str(e.value)
    assert "broken_mod:Metric" in text and "RuntimeError: kaput at import" in text and "broken-dist" in text


def test_missing_dependency_declared_in_requires(site):
    write_module(site, "needy_mod", OPTIMIZER_SOURCE.format(cls="Needy", name="needy",
                                                            requires="{'nonexistent_pkg_xyz': 'fancy'}"))
    make_dist(site, "needy-dist", {"drivepose.optimizers": {"needy": "needy_mod:Needy"}},
              requires_dist=("nonexistent-pkg-xyz>=1; extra == 'fancy'",), extras=("fancy",))
    with pytest.raises(MissingDependencyError) as e:
        load_plugin("optimizer", "needy")
    text = str(e.value)
    assert "'nonexistent_pkg_xyz'" in text and "pip install 'needy-dist[fancy]'" in text
    # `plugins show` still describes it (and says what is missing)
    assert load_plugin("optimizer", "needy", requirements=False).__name__ == "Needy"


def test_missing_dependency_imported_at_module_level(site):
    write_module(site, "eager_mod", "import nonexistent_pkg_abc.sub\n")
    make_dist(site, "eager-dist", {"drivepose.metrics": {"eager": "eager_mod:Metric"}},
              requires_dist=("nonexistent_pkg_abc; extra == 'heavy'",), extras=("heavy",))
    make_dist(site, "eager2-dist", {"drivepose.metrics": {"eager2": "eager_mod:Metric"}})
    with pytest.raises(MissingDependencyError) as e:
        load_plugin("metric", "eager")
    assert "'nonexistent_pkg_abc'" in str(e.value) and "pip install 'eager-dist[heavy]'" in str(e.value)
    sys.modules.pop("eager_mod", None)
    with pytest.raises(MissingDependencyError, match="pip install nonexistent_pkg_abc"):
        load_plugin("metric", "eager2")  # no extra declares it: name the package


def test_two_distributions_claiming_one_name(site, monkeypatch):
    write_module(site, "alpha_mod", OPTIMIZER_SOURCE.format(cls="Alpha", name="same", requires="{}"))
    write_module(site, "beta_mod", OPTIMIZER_SOURCE.format(cls="Beta", name="same", requires="{}"))
    make_dist(site, "alpha-dist", {"drivepose.optimizers": {"same": "alpha_mod:Alpha"}})
    make_dist(site, "beta-dist", {"drivepose.optimizers": {"same": "beta_mod:Beta"}})
    claims = [p for p in list_plugins("optimizer") if p.name == "same"]
    assert sorted(p.distribution for p in claims) == ["alpha-dist", "beta-dist"]
    assert all(p.conflicts for p in claims)
    with pytest.raises(PluginError) as e:
        load_plugin("optimizer", "same")
    text = str(e.value)
    assert "alpha-dist" in text and "beta-dist" in text and "claimed by 2 distributions" in text
    assert "pip uninstall" in text and "DRIVEPOSE_PLUGINS=" in text
    # the env override settles it
    monkeypatch.setenv(plugins.ENV_VAR, "optimizer:same=beta_mod:Beta")
    assert load_plugin("optimizer", "same").__name__ == "Beta"


def test_env_override_adds_and_replaces(site, monkeypatch):
    write_module(site, "envpkg/mod", OPTIMIZER_SOURCE.format(cls="EnvOpt", name="env_opt", requires="{}"))
    write_module(site, "envpkg/other", OPTIMIZER_SOURCE.format(cls="Other", name="installed", requires="{}"))
    make_dist(site, "inst-dist", {"drivepose.optimizers": {"installed": "envpkg.other:Missing"}})
    monkeypatch.setenv(plugins.ENV_VAR, " optimizer:env_opt=envpkg.mod:EnvOpt ;\noptimizer : installed = "
                                        "envpkg.other:Other;")
    found = {p.name: p for p in list_plugins("optimizer")}
    assert found["env_opt"] == PluginInfo("env_opt", "optimizer", None, None, "envpkg.mod:EnvOpt", "env")
    assert found["installed"].source == "env"
    assert load_plugin("optimizer", "env_opt").__name__ == "EnvOpt"
    assert load_plugin("optimizer", "installed").__name__ == "Other"
    for bad, message in [("optimizer:x", "malformed entry"), ("gadget:x=a:B", "unknown plugin kind 'gadget'"),
                         ("metric:x=not a target", "malformed entry"), ("metric:x=mod.only", "is not MODULE:ATTR")]:
        monkeypatch.setenv(plugins.ENV_VAR, bad)
        with pytest.raises(PluginError, match=message) as e:
            list_plugins()
        assert "DRIVEPOSE_PLUGINS" in str(e.value)


def test_create_plugin_applies_config(site, monkeypatch):
    write_module(site, "cfg_mod", OPTIMIZER_SOURCE.format(cls="Cfg", name="cfg", requires="{}"))
    monkeypatch.setenv(plugins.ENV_VAR, "optimizer:cfg=cfg_mod:Cfg")
    instance = plugins.create_plugin("optimizer", "cfg", overrides=["steps=7"])
    assert instance.config.steps == 7


# --- CLI (in process) ---------------------------------------------------------------------------------------
def test_cli_show_and_error_contract(site, monkeypatch, capsys):
    write_module(site, "show_mod", OPTIMIZER_SOURCE.format(cls="Shown", name="shown", requires="{'nonexistent_q': 'q'}")
                 + textwrap.dedent('''
                 from drivepose.plugin_api import MetricValue
                 class Met:
                     """Counts things."""
                     name = "met"
                     unit = "px"
                     higher_is_better = False
                     needs = ("camera",)
                     @dataclass
                     class Config:
                         radius: float = 2.0
                     def __init__(self, config):
                         self.config = config
                     def evaluate(self, scene, poses, subsequence, workdir, progress):
                         return MetricValue(1.0, "px")
                 '''))
    monkeypatch.setenv(plugins.ENV_VAR, "optimizer:shown=show_mod:Shown;metric:met=show_mod:Met")
    assert main(["plugins", "show", "optimizer", "shown", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["name"] == "shown" and doc["source"] == "env" and doc["doc"] == "A test optimizer."
    assert doc["config"] == [{"name": "steps", "type": "int", "default": 3, "help": "number of steps"}]
    assert doc["requires"] == {"nonexistent_q": {"extra": "q", "installed": False}}
    assert main(["plugins", "show", "metric", "met", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert (doc["unit"], doc["higher_is_better"], doc["needs"]) == ("px", False, ["camera"])
    assert main(["plugins", "show", "metric", "met"]) == 0
    out = capsys.readouterr().out
    assert "radius" in out and "lower is better" in out
    assert main(["plugins", "list"]) == 0
    assert "shown" in capsys.readouterr().out
    # errors: DriveposeError -> one line, exit 1; usage errors -> exit 2
    assert main(["plugins", "show", "metric", "mett"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: unknown metric 'mett'") and "did you mean 'met'" in err and err.count("\n") == 1
    assert main(["plugins", "show", "gadget", "x"]) == 2


def test_missing_module_inside_the_plugin_package_is_not_a_missing_dependency(site):
    write_module(site, "ownpkg/mod", "from ownpkg import helpers_that_do_not_exist\n")
    (site / "ownpkg" / "mod.py").write_text("import ownpkg.helpers_gone\n")
    make_dist(site, "own-dist", {"drivepose.metrics": {"own": "ownpkg.mod:Metric"}})
    with pytest.raises(PluginError, match="module 'ownpkg.helpers_gone' not found") as e:
        load_plugin("metric", "own")
    assert not isinstance(e.value, MissingDependencyError) and "reinstall own-dist" in str(e.value)
