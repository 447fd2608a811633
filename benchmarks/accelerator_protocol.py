"""The paper protocol on whatever JAX device is there (a GPU when one is lent), prepared to run as
one command inside a short device lease: 10 and 100 seeds, each with and without
`parallel_tasks` (a window's tasks vmapped: the loop's sequential depth falls N-fold, which is
what an accelerator's width can use and a 2-core CPU cannot: docs/RESULTS.md, "Window-parallel
tasks").

Two protocols, each a list of cases `pblrl run FILE --seeds S --tasks T --set N=...
parallel_tasks=B --chunk C`, every case in its own process (a fresh persistent cache, so compile
is cold) with a wall-clock limit; a case that would not finish its tasks inside the limit runs
fewer (`--tasks` per case below) and is reported per task, marked as such:

- `cartpole` (the default): experiments/default.yaml at N = 50;
- `halfcheetah`: experiments/halfcheetah_vel.yaml's PB-LRL at N = 25 on MJX (`--backend`
  switches the physics: `mujoco` is the CPU path, for a try here).

Prints a markdown table and writes it with every case's summary.json fields to
OUT/accelerator_protocol_<protocol>.json:

    python benchmarks/accelerator_protocol.py --out runs/accelerator      # ~8 min on one GPU
    python benchmarks/accelerator_protocol.py --out runs/accelerator --protocol halfcheetah
    python benchmarks/accelerator_protocol.py --out /tmp/a --scale 0.05 --case-limit 120  # a try on a CPU
    python benchmarks/accelerator_protocol.py --out /tmp/a --protocol halfcheetah --backend mujoco \
        --scale 0.1 --case-limit 300

Run from the repository root with the package importable (`pip install -e .`, or
PYTHONPATH=. where jax, flax, optax and orbax are installed: CartPole needs neither gymnax's
environments nor MuJoCo; HalfCheetah needs brax's assets and mujoco-mjx).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

# protocol: (experiment file, fixed --set values, N, [(seeds, parallel_tasks, tasks)]). The
# sequential cases take one task after another, so they get fewer tasks to fit a lease; s per
# task then carries over (CartPole's episodes are longest late in a run, so its early tasks are
# cheaper; HalfCheetah's are always 200 steps: the table says how many tasks each case ran).
PROTOCOLS = {
    "cartpole": ("experiments/default.yaml", (), 50,
                 [(10, 1, 400), (10, 50, 2000), (100, 1, 200), (100, 50, 2000)]),
    "halfcheetah": ("experiments/halfcheetah_vel.yaml", ("method=pblrl",), 25,
                    [(10, 1, 50), (10, 25, 500), (100, 25, 500)]),
}
FIELDS = ("wall_s", "compile_s", "run_s", "tasks_per_s", "mean_return_all_tasks",
          "env_steps_taken", "env_steps_per_s_taken", "n_tasks", "n_seeds")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="folder for the runs and the JSON")
    ap.add_argument("--case-limit", type=float, default=150.0,
                    help="seconds each case may run before it is stopped (default 150)")
    ap.add_argument("--scale", type=float, default=1.0,
                    help="multiply every case's task count (rounded to a multiple of 50)")
    ap.add_argument("--protocol", choices=sorted(PROTOCOLS), default="cartpole",
                    help="which cases (default cartpole)")
    ap.add_argument("--backend", choices=("mjx", "mujoco"), default="mjx",
                    help="halfcheetah: the physics (default mjx, the accelerator's path)")
    a = ap.parse_args()
    if not 0 < a.scale <= 1:
        raise SystemExit(f"--scale {a.scale} must be in (0, 1]")
    path, fixed, n, cases = PROTOCOLS[a.protocol]
    fixed = list(fixed) + [f"N={n}"]
    if a.protocol == "halfcheetah":
        fixed.append(f"env_kwargs.backend={a.backend}")
    os.makedirs(a.out, exist_ok=True)
    import jax  # the device the cases will see

    device = f"{jax.devices()[0].platform}: {jax.devices()[0].device_kind}, jax {jax.__version__}"
    print(f"device {device}", flush=True)
    rows = []
    for seeds, block, tasks in cases:
        tasks = max(50, int(round(tasks * a.scale / 50)) * 50)
        chunk = min(tasks, 200 if a.protocol == "cartpole" else 50)
        name = f"{a.protocol}_s{seeds}_b{block}"
        run_dir = os.path.join(a.out, name)
        cmd = [sys.executable, "-m", "pblrl_jax.cli", "run", path,
               "--seeds", str(seeds), "--tasks", str(tasks), "--chunk", str(chunk),
               "--checkpoint-every", str(chunk), "--set", *fixed, f"parallel_tasks={block}",
               "--out", run_dir, "--overwrite", "--cache-dir",
               os.path.join(a.out, f"cache_{name}"), "--quiet", "--no-plot"]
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
    with open(os.path.join(a.out, f"accelerator_protocol_{a.protocol}.json"), "w") as f:
        json.dump({"device": device, "protocol": a.protocol, "file": path, "set": fixed,
                   "cases": rows}, f, indent=1)
    print(f"\n{device}; {path} --set {' '.join(fixed)}\n")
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
