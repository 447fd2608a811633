"""A cold start of the README's default run, whole: `pblrl run experiments/default.yaml` with
the persistent compilation cache off, in a fresh process, its compile and run seconds as the
run prints them, the process's wall seconds, and how many XLA programs it compiled. Prints one
JSON line per repeat, then one with the medians:

    python benchmarks/cold_start.py                      # 3 repeats of experiments/default.yaml
    python benchmarks/cold_start.py --repeats 5 --tree /tmp/old_tree   # another checkout's code
    python benchmarks/cold_start.py experiments/tiny.yaml --set horizon=100

`--tree DIR` runs the package of another checkout (`PYTHONPATH=DIR`, in DIR, the config
path taken relative to it), e.g. a `git worktree` of an earlier commit, so that two versions can be timed alternately on the same machine
(`--tree` given twice: the repeats alternate between the trees, each line says which).
`compile_s` is what the run reports as compiling (its chunk programs, traced, lowered and
compiled); `wall_s` includes the imports, the init program, every small program and the writing
of the run directory; `programs` counts the XLA programs the process compiled, `xla_s` their
backend compile seconds (`JAX_LOG_COMPILES`), `init_xla_s` the init program's share.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time

_TOTALS = re.compile(r"\(([\d.]+) s running, ([\d.]+) s compiling in total\)")
_XLA = re.compile(r"Finished XLA compilation of (\S+) in ([\d.eE+-]+) sec")


def one(config: str, sets: list, tree: str | None) -> dict:
    """One cold run in a subprocess: {compile_s, run_s, wall_s, programs}."""
    env = dict(os.environ, PBLRL_JAX_CACHE="off", JAX_LOG_COMPILES="1")
    if tree:
        env["PYTHONPATH"] = os.path.abspath(tree) + os.pathsep + env.get("PYTHONPATH", "")
    with tempfile.TemporaryDirectory() as d:
        cmd = [sys.executable, "-m", "pblrl_jax.cli", "run", config, "--out",
               os.path.join(d, "run"), "--no-plot"] + [x for s in sets for x in ("--set", s)]
        t0 = time.perf_counter()
        # In the tree: `python -m` puts the working directory first on sys.path.
        p = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=tree)
        wall = time.perf_counter() - t0
    if p.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed ({p.returncode}):\n{p.stderr[-2000:]}")
    m = _TOTALS.search(p.stdout + p.stderr)
    if m is None:
        raise SystemExit(f"no totals line in the run's output:\n{p.stdout[-2000:]}")
    xla = [(name, float(sec)) for name, sec in _XLA.findall(p.stderr)]
    return {"tree": tree or ".", "compile_s": float(m.group(2)), "run_s": float(m.group(1)),
            "wall_s": round(wall, 2), "programs": len(xla),
            "xla_s": round(sum(sec for _, sec in xla), 2),
            "init_xla_s": round(sum(sec for name, sec in xla if "init" in name), 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config", nargs="?", default="experiments/default.yaml")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--tree", action="append", default=[], metavar="DIR",
                    help="run this checkout's package (repeatable: alternate between them)")
    a = ap.parse_args()
    trees = a.tree or [None]
    rows = []
    for _ in range(a.repeats):
        for tree in trees:
            rows.append(one(a.config, a.set, tree))
            print(json.dumps(rows[-1]), flush=True)
    for tree in trees:
        mine = [r for r in rows if r["tree"] == (tree or ".")]
        print(json.dumps({"tree": tree or ".", "median_of": len(mine), **{
            k: statistics.median(r[k] for r in mine)
            for k in ("compile_s", "run_s", "wall_s", "programs", "xla_s", "init_xla_s")}}))


if __name__ == "__main__":
    main()
