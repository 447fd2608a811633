"""Lines per module and each module's longest function, for a checkout or a git commit.

    python scripts/module_sizes.py              # the working tree
    python scripts/module_sizes.py d2ff325^     # a commit (read with `git show`)

Prints one row per module of pblrl_jax/ and envs/: lines, the longest function (a def at any
depth, its own lines including nested defs) and its length, then the lines per layer (a module's
layer is its first folder; a commit before the layer folders is counted by where each module
now lives) and the functions of the shell (runs, commands, cli) over 80 lines.
"""

from __future__ import annotations

import ast
import subprocess
import sys

ROOT = __file__.rsplit("/scripts/", 1)[0]


def files(commit: str | None) -> dict[str, str]:
    if commit is None:
        out = subprocess.run(["git", "ls-files", "pblrl_jax", "envs"], cwd=ROOT, check=True,
                             capture_output=True, text=True).stdout.split()
        return {p: open(f"{ROOT}/{p}").read() for p in out if p.endswith(".py")}
    out = subprocess.run(["git", "ls-tree", "-r", "--name-only", commit, "pblrl_jax", "envs"],
                         cwd=ROOT, check=True, capture_output=True, text=True).stdout.split()
    return {p: subprocess.run(["git", "show", f"{commit}:{p}"], cwd=ROOT, check=True,
                              capture_output=True, text=True).stdout
            for p in out if p.endswith(".py")}


def longest(src: str) -> tuple[str, int]:
    best = ("-", 0)
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            n = node.end_lineno - node.lineno + 1
            if n > best[1]:
                best = (node.name, n)
    return best


def long_functions(src: str, limit: int = 80) -> list[tuple[str, int]]:
    return [(node.name, node.end_lineno - node.lineno + 1) for node in ast.walk(ast.parse(src))
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            and node.end_lineno - node.lineno + 1 > limit]


LAYERS = ("envs", "core", "runs", "analysis", "viz", "commands", "cli")
SHELL = ("runs", "commands", "cli")  # where no function may pass 80 lines


def layer_of(path: str) -> str:
    """A file's layer from its path: its first folder under pblrl_jax/ (or envs/); a module of
    the flat layout before the layer folders is placed where it now lives
    (`pblrl_jax.legacy_names.MOVED`)."""
    parts = path[:-3].split("/")
    if parts[0] == "envs":
        return "envs"
    if len(parts) > 2 and parts[1] in LAYERS:
        return parts[1]
    if parts[1] in ("cli", "__init__", "legacy_names"):
        return "cli"
    sys.path.insert(0, ROOT)
    from pblrl_jax.legacy_names import new_name

    home = new_name(".".join(parts).removesuffix(".__init__"))
    return home.split(".")[1] if home else "core"


def main(argv) -> None:
    commit = argv[0] if argv else None
    srcs = files(commit)
    totals = dict.fromkeys(LAYERS, 0)
    print(f"{'module':44} {'lines':>6}  longest function")
    long_ones = []
    for path in sorted(srcs):
        src = srcs[path]
        lines = src.count("\n")
        name, n = longest(src)
        layer = layer_of(path)
        totals[layer] += lines
        if layer in SHELL:
            long_ones += [(path, f, k) for f, k in long_functions(src)]
        print(f"{path:44} {lines:6d}  {name} ({n})")
    print("lines per layer: " + ", ".join(f"{k} {v}" for k, v in totals.items()))
    print(f"core (envs + core) {totals['envs'] + totals['core']}, shell (runs, analysis, viz, "
          f"commands, cli) {sum(totals[k] for k in LAYERS[2:])}")
    print("shell functions over 80 lines: " + (", ".join(f"{p}:{f} ({k})" for p, f, k in long_ones)
                                                or "none"))


if __name__ == "__main__":
    main(sys.argv[1:])
