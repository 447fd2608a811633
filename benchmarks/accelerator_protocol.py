"""The paper protocol on whatever JAX device is there (a GPU when one is lent), prepared to run as
one command inside a short device lease: 10 and 100 seeds, each with and without
`parallel_tasks` (a window's tasks vmapped: the loop's sequential depth falls N-fold, which is
what an accelerator's width can use and a 2-core CPU cannot: docs/RESULTS.md, "Window-parallel
tasks").

Each case is `pblrl run experiments/default.yaml --seeds S --tasks T --set N=50
parallel_tasks=B --chunk C` in its own process (a fresh persistent cache, so compile is cold),
with a wall-clock limit; a case that would not finish its tasks inside the limit runs fewer
(`--tasks` per case below) and is reported per task, marked as such. Prints a markdown table and
writes it with every case's summary.json fields to OUT/accelerator_protocol.json:

    python benchmarks/accelerator_protocol.py --out runs/accelerator      # ~8 min on one GPU
    python benchmarks/accelerator_protocol.py --out /tmp/a --scale 0.05 --case-limit 120  # a try on a CPU

Run from the repository root with the package importable (`pip install -e .`, or
PYTHONPATH=. where jax, flax, optax and orbax are installed: CartPole needs neither gymnax's
environments nor MuJoCo).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

# (seeds, parallel_tasks, tasks): the sequential cases take one task after another, so they get
# fewer tasks to fit a lease; s per task then carries over (episodes are longest late in a run,
# so early tasks are cheaper: the table says how many tasks each case ran).
CASES = [(10, 1, 400), (10, 50, 2000), (100, 1, 200), (100, 50, 2000)]
FIELDS = ("wall_s", "compile_s", "run_s", "tasks_per_s", "mean_return_all_tasks",
          "env_steps_taken", "env_steps_per_s_taken", "n_tasks", "n_seeds")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="folder for the runs and the JSON")
    ap.add_argument("--case-limit", type=float, default=150.0,
                    help="seconds each case may run before it is stopped (default 150)")
    ap.add_argument("--scale", type=float, default=1.0,
                    help="multiply every case's task count (rounded to a multiple of 50)")
    a = ap.parse_args()
    if not 0 < a.scale <= 1:
        raise SystemExit(f"--scale {a.scale} must be in (0, 1]")
    os.makedirs(a.out, exist_ok=True)
    import jax  # the device the cases will see

    device = f"{jax.devices()[0].platform}: {jax.devices()[0].device_kind}, jax {jax.__version__}"
    print(f"device {device}", flush=True)
    rows = []
    for seeds, block, tasks in CASES:
        tasks = max(50, int(round(tasks * a.scale / 50)) * 50)
        chunk = min(tasks, 200)
        name = f"s{seeds}_b{block}"
        run_dir = os.path.join(a.out, name)
        cmd = [sys.executable, "-m", "pblrl_jax.cli", "run", "experiments/default.yaml",
               "--seeds", str(seeds), "--tasks", str(tasks), "--chunk", str(chunk),
               "--set", "N=50", f"parallel_tasks={block}", "--out", run_dir, "--overwrite",
               "--cache-dir", os.path.join(a.out, f"cache_{name}"), "--quiet", "--no-plot"]
        t0 = time.perf_counter()
        try:
            rc = subprocess.run(cmd, timeout=a.case_limit).returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
        wall = time.perf_counter() - t0
        row = {"case": name, "seeds": seeds, "parallel_tasks": block, "tasks": tasks,
               "rc": rc, "process_wall_s": wall}
        summary = os.path.join(run_dir, "summary.json")
        if rc == 0 and os.path.exists(summary):
            with open(summary) as f:
                s = json.load(f)
            row.update({k: s.get(k) for k in FIELDS})
            row["s_per_task"] = s["run_s"] / s["n_tasks"]
        rows.append(row)
        print(json.dumps(row), flush=True)
    with open(os.path.join(a.out, "accelerator_protocol.json"), "w") as f:
        json.dump({"device": device, "cases": rows}, f, indent=1)
    print(f"\n{device}\n")
    print("| seeds | parallel_tasks | tasks run | process wall s | compile s | run s | s per task "
          "| mean return | env steps/s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "run_s" not in r:
            print(f"| {r['seeds']} | {r['parallel_tasks']} | {r['tasks']} | {r['process_wall_s']:.1f} "
                  f"| not finished ({r['rc']}) | | | | |")
            continue
        print(f"| {r['seeds']} | {r['parallel_tasks']} | {r['n_tasks']} | {r['process_wall_s']:.1f} "
              f"| {r['compile_s']:.1f} | {r['run_s']:.1f} | {r['s_per_task']:.4f} "
              f"| {r['mean_return_all_tasks']:.2f} | {r['env_steps_per_s_taken']:.3g} |")


if __name__ == "__main__":
    main()
