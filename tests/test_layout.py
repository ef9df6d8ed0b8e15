"""The layers point one way (services -> workers -> protocol), and so do the sub-packages of
`services`; the project installs under the one import name `lucidgames`."""

import ast
import os
import pathlib
import subprocess
import sys
from importlib import metadata

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
LAYERS = ("protocol", "workers", "services")  # lowest first
# the sub-packages of services, lowest first: each may import those before it, never one after
SERVICES = ("planning", "estimation", "dispatch", "scene", "coordinator", "sim", "tools", "cli")
MAX_FUNCTION_LINES = 80
MAX_MODULE_LINES = 400


def _module_of(path: pathlib.Path, layer: str) -> str:
    """The dotted name a file of a layer folder installs as (lucidgames.<layer>....)."""
    rel = path.relative_to(ROOT / layer).with_suffix("")
    parts = [p for p in rel.parts if p != "__init__"]
    return ".".join(["lucidgames", layer, *parts])


def _imports(path: pathlib.Path, layer: str) -> set[tuple[str, int]]:
    """(absolute module name, line) of every import of a module, relative ones resolved."""
    me = _module_of(path, layer)
    package = me if path.name == "__init__.py" else me.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update((a.name, node.lineno) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            out.add((name, node.lineno))
    return out


def _imported_layers(path: pathlib.Path, layer: str) -> set[tuple[str, int]]:
    """(layer, line) of every project layer a module imports; "bare X" for an import of a layer
    by its folder's name."""
    out = set()
    for name, line in _imports(path, layer):
        parts = name.split(".")
        if parts[0] in LAYERS:
            out.add((f"bare {parts[0]}", line))
        elif parts[0] == "lucidgames" and len(parts) > 1 and parts[1] in LAYERS:
            out.add((parts[1], line))
    return out


def _imported_services(path: pathlib.Path) -> set[tuple[str, int]]:
    """(sub-package of services, line) of every import of one."""
    out = set()
    for name, line in _imports(path, "services"):
        parts = name.split(".")
        if parts[:2] == ["lucidgames", "services"] and len(parts) > 2:
            out.add((parts[2], line))
    return out


@pytest.mark.parametrize("layer", LAYERS)
def test_no_layer_imports_a_higher_one_or_a_bare_name(layer):
    allowed = set(LAYERS[: LAYERS.index(layer) + 1])
    bad = []
    for path in sorted((ROOT / layer).rglob("*.py")):
        for imported, line in _imported_layers(path, layer):
            if imported not in allowed:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {imported}")
    assert not bad, "\n".join(bad)


def test_every_module_of_services_is_in_a_known_sub_package():
    loose = [p.name for p in (ROOT / "services").glob("*.py") if p.name != "__init__.py"]
    assert not loose, f"modules outside the sub-packages: {loose}"
    subs = sorted(p.name for p in (ROOT / "services").iterdir() if (p / "__init__.py").exists())
    assert subs == sorted(SERVICES)


def test_no_sub_package_of_services_imports_a_higher_one():
    bad = []
    for sub in SERVICES:
        allowed = set(SERVICES[: SERVICES.index(sub) + 1])
        for path in sorted((ROOT / "services" / sub).rglob("*.py")):
            for imported, line in _imported_services(path):
                if imported not in allowed:
                    bad.append(f"{path.relative_to(ROOT)}:{line} imports services.{imported}")
    assert not bad, "\n".join(bad)


def test_the_checker_sees_an_upward_import(tmp_path):
    """The checks above must be able to fail: an upward import, a bare name and a relative
    import that climbs out of its sub-package are caught."""
    layer = tmp_path / "services" / "planning"
    layer.mkdir(parents=True)
    f = layer / "m.py"
    f.write_text("from lucidgames.services.cli import main\nimport workers.sqp\nfrom . import codec\n"
                 "from ..coordinator.core import CoordinatorCore\nfrom .robust import x\n")
    global ROOT
    saved, ROOT = ROOT, tmp_path
    try:
        assert _imported_layers(f, "services") == {("services", 1), ("bare workers", 2), ("services", 3),
                                                   ("services", 4), ("services", 5)}
        assert _imported_services(f) == {("cli", 1), ("planning", 3), ("coordinator", 4), ("planning", 5)}
    finally:
        ROOT = saved


@pytest.mark.slow
def test_the_only_top_level_name_installed_is_lucidgames(tmp_path):
    dist = metadata.distribution("lucidgames")
    assert dist.read_text("top_level.txt").split() == ["lucidgames"]
    owned = sorted(k for k, v in metadata.packages_distributions().items() if "lucidgames" in v)
    assert owned == ["lucidgames"]
    # from a folder that is not the repository, the bare layer names do not import as ours
    code = ("import importlib.util as u, lucidgames.protocol as p, lucidgames.services.cli.main as c;"
            "print([n for n in ('protocol', 'workers', 'services') if u.find_spec(n)]);"
            "print(p.__file__)")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=60,
                         env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"})
    assert out.returncode == 0, out.stderr
    found, where = out.stdout.splitlines()
    assert found == "[]"
    assert "protocol" in where


@pytest.mark.slow
def test_below_the_zenoh_shell_nothing_imports_zenoh(tmp_path):
    """The coordinator's core, its methods and the estimator and planner run without Zenoh."""
    pure = ["lucidgames.services.coordinator.core", "lucidgames.services.coordinator.tracking",
            "lucidgames.services.estimation.estimator", "lucidgames.services.planning.planner",
            "lucidgames.services.dispatch.batch", "lucidgames.workers.solver"]
    code = f"import sys\nfor m in {pure!r}: __import__(m)\nprint('zenoh' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def _python_files():
    for layer in LAYERS:
        yield from sorted((ROOT / layer).rglob("*.py"))


def test_no_function_is_longer_than_the_limit():
    long = []
    for path in _python_files():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}: {n} lines")
    assert not long, "\n".join(long)


def test_no_module_is_longer_than_the_limit():
    long = [f"{p.relative_to(ROOT)}: {n} lines" for p in _python_files()
            if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES]
    assert not long, "\n".join(long)
