"""The package's layers: every module imports on its own, the import graph (lazy imports
included) has no cycle, and dependencies point one way: cli -> commands -> run directory,
driver, checkpoint, YAML -> core -> envs."""

import ast
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("pblrl_jax", "envs")

# The layers, lowest first; a module may import only from its own layer or lower ones.
LAYERS = {
    "envs": 0,
    "core": 1,  # everything in pblrl_jax not named below
    "shell": 2,
    "commands": 3,
    "cli": 4,
}
SHELL = {"pblrl_jax.runs.driver", "pblrl_jax.runs.rundir", "pblrl_jax.runs.checkpoint", "pblrl_jax.runs.experiment_file",
         "pblrl_jax.runs.experiment", "pblrl_jax.runs.sweep", "pblrl_jax.viz.plotting",
         "pblrl_jax.runs.compilation_cache", "pblrl_jax.viz.export", "pblrl_jax.runs.footprint",
         "pblrl_jax.runs.plugins", "pblrl_jax.runs.tracking", "pblrl_jax.runs.runformat"}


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
    if mod.startswith("envs"):
        return LAYERS["envs"]
    if mod == "pblrl_jax.cli":
        return LAYERS["cli"]
    if mod.startswith("pblrl_jax.commands"):
        return LAYERS["commands"]
    if mod in SHELL:
        return LAYERS["shell"]
    return LAYERS["core"]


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


def test_dependencies_point_one_way():
    wrong = [(m, d) for m, deps in GRAPH.items() for d in deps if _layer(d) > _layer(m)]
    assert not wrong, f"imports against the layering (module -> dependency): {wrong}"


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
