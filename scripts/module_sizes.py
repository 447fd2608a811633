"""Lines per module and each module's longest function, for a checkout or a git commit.

    python scripts/module_sizes.py              # the working tree
    python scripts/module_sizes.py d2ff325^     # a commit (read with `git show`)

Prints one row per module of pblrl_jax/ and envs/: lines, the longest function (a def at any
depth, its own lines including nested defs) and its length, then the totals of the core (envs and
the core layer) and the shell (shell, commands, cli), as tests/test_architecture.py draws them.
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


def layers():
    """tests/test_architecture.py's layer drawing (today's, for any commit)."""
    sys.path.insert(0, f"{ROOT}/tests")
    import test_architecture as arch
    return arch


def main(argv) -> None:
    commit = argv[0] if argv else None
    srcs = files(commit)
    arch = layers()
    totals = {"core": 0, "shell": 0}
    print(f"{'module':40} {'lines':>6}  longest function")
    for path in sorted(srcs):
        src = srcs[path]
        lines = src.count("\n")
        name, n = longest(src)
        mod = path[:-3].replace("/", ".")
        shell = arch._layer(mod.removesuffix(".__init__")) >= arch.LAYERS["shell"]
        layer = "shell" if shell else "core"
        totals[layer] += lines
        print(f"{path:40} {lines:6d}  {name} ({n})")
    print(f"core {totals['core']} lines, shell {totals['shell']} lines "
          f"({totals['shell'] / max(totals['core'], 1):.2f}x)")


if __name__ == "__main__":
    main(sys.argv[1:])
