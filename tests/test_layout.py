"""The layers point one way (services -> workers -> protocol) and the project installs under the
one import name `lucidgames`."""

import ast
import os
import pathlib
import subprocess
import sys
from importlib import metadata

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
LAYERS = ("protocol", "workers", "services")  # lowest first
MAX_FUNCTION_LINES = 80


def _imported_layers(path: pathlib.Path, layer: str) -> set[tuple[str, int]]:
    """(layer, line) of every project layer a module imports, relative imports resolved."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                # inside one layer folder: `.x` stays in it, `..x` would leave it
                names = [f"lucidgames.{layer}" if node.level == 1 else f"lucidgames.{node.module}"]
            else:
                names = [node.module or ""]
        for n in names:
            parts = n.split(".")
            if parts[0] in LAYERS:
                out.add((f"bare {parts[0]}", node.lineno))
            elif parts[0] == "lucidgames" and len(parts) > 1 and parts[1] in LAYERS:
                out.add((parts[1], node.lineno))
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


def test_the_checker_sees_an_upward_import(tmp_path):
    """The check above must be able to fail: an upward import and a bare name are caught."""
    f = tmp_path / "m.py"
    f.write_text("from lucidgames.services.cli import main\nimport workers.sqp\nfrom . import codec\n")
    assert _imported_layers(f, "protocol") == {("services", 1), ("bare workers", 2), ("protocol", 3)}


def test_the_only_top_level_name_installed_is_lucidgames(tmp_path):
    dist = metadata.distribution("lucidgames")
    assert dist.read_text("top_level.txt").split() == ["lucidgames"]
    owned = sorted(k for k, v in metadata.packages_distributions().items() if "lucidgames" in v)
    assert owned == ["lucidgames"]
    # from a folder that is not the repository, the bare layer names do not import as ours
    code = ("import importlib.util as u, lucidgames.protocol as p, lucidgames.services.cli as c;"
            "print([n for n in ('protocol', 'workers', 'services') if u.find_spec(n)]);"
            "print(p.__file__)")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=60,
                         env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"})
    assert out.returncode == 0, out.stderr
    found, where = out.stdout.splitlines()
    assert found == "[]"
    assert "protocol" in where



def test_no_function_is_longer_than_the_limit():
    long = []
    for layer in LAYERS:
        for path in sorted((ROOT / layer).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    n = node.end_lineno - node.lineno + 1
                    if n > MAX_FUNCTION_LINES:
                        long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}: {n} lines")
    assert not long, "\n".join(long)
