"""The package's layers, read from the paths alone: a module's layer is its first folder under
`pblrl_jax/` (`cli.py` its own, the package's `__init__` and `legacy_names` the public face) or
`envs/`. Every module imports on its own, the import graph (lazy imports included) has no cycle,
dependencies point one way, and no command imports another command."""

import ast
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("pblrl_jax", "envs")

# Lowest first; a module may import only from its own layer or lower ones.
ORDER = ("envs", "core", "runs", "analysis", "viz", "commands", "cli", "face")
LAYERS = {name: i for i, name in enumerate(ORDER)}
FOLDERS = {"core", "runs", "analysis", "viz", "commands"}


def _modules() -> dict:
    out = {}
    for pkg in PACKAGES:
        for dirpath, _, files in os.walk(os.path.join(ROOT, pkg)):
            for f in files:
                if f.endswith(".py"):
                    rel = os.path.relpath(os.path.join(dirpath, f), ROOT)[:-3]
                    name = rel.replace(os.sep, ".")
                    out[name.removesuffix(".__init__")] = os.path.join(dirpath, f)
    return out


MODULES = _modules()


def _layer(mod: str) -> int:
    parts = mod.split(".")
    if parts[0] == "envs":
        return LAYERS["envs"]
    if len(parts) > 1 and parts[1] in FOLDERS:
        return LAYERS[parts[1]]
    if parts[1:] == ["cli"]:
        return LAYERS["cli"]
    if parts[1:] in ([], ["legacy_names"]):
        return LAYERS["face"]
    raise AssertionError(f"{mod}: a module of pblrl_jax/ outside a layer folder")


@pytest.mark.unit
def test_every_module_has_a_layer():
    for m in MODULES:
        _layer(m)


def _imports(path: str) -> set:
    """Every project module that `path` imports, at the top or inside functions."""
    tree = ast.parse(open(path).read())
    found = set()
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        for n in names:
            if n in MODULES:
                found.add(n)
    return found


GRAPH = {m: _imports(p) - {m} for m, p in MODULES.items()}


@pytest.mark.unit
def test_no_import_cycle():
    # A package's __init__ importing its own submodules is not a cycle of concepts.
    graph = {m: {d for d in deps if not d.startswith(m + ".")} for m, deps in GRAPH.items()}
    state = {}

    def visit(m, path):
        state[m] = "active"
        for d in sorted(graph[m]):
            if state.get(d) == "active":
                pytest.fail("import cycle: " + " -> ".join(path + [m, d]))
            if d not in state:
                visit(d, path + [m])
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [])


@pytest.mark.unit
def test_dependencies_point_one_way():
    wrong = [(m, d) for m, deps in GRAPH.items() for d in deps if _layer(d) > _layer(m)]
    assert not wrong, f"imports against the layering (module -> dependency): {wrong}"


@pytest.mark.unit
def test_no_command_imports_another():
    wrong = [(m, d) for m, deps in GRAPH.items() for d in deps
             if m.startswith("pblrl_jax.commands.") and d.startswith("pblrl_jax.commands.")
             and d != "pblrl_jax.commands.flags"]
    assert not wrong, f"a command importing another command (module -> dependency): {wrong}"


def test_each_module_imports_alone():
    """Each module in a fresh interpreter of its own (two at a time: two cores)."""
    from concurrent.futures import ThreadPoolExecutor

    def one(name):
        r = subprocess.run([sys.executable, "-c", f"import {name}"], capture_output=True,
                           text=True, cwd=ROOT, timeout=300)
        return name, r.returncode, r.stderr[-1500:]

    with ThreadPoolExecutor(2) as pool:
        for name, rc, err in pool.map(one, sorted(MODULES)):
            assert rc == 0, f"{name}: {err}"
