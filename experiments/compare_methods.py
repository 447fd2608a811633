"""PB-LRL against single-task VPG and MAML on the CartPole settings of the paper (Figs 2-3).

For each setting and method: S seeds x T tasks through the same jitted loop; prints and writes a
markdown table of the mean per-task training return (mean over all of a task's episodes) over
all tasks and over the last 200 tasks, mean +- std across seeds, and wall time.

    python experiments/compare_methods.py --seeds 10 --tasks 2000 --out docs/results_methods.md
    python experiments/compare_methods.py --seeds 2 --tasks 100 --settings goal-0.1   # quick look
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from pblrl_jax import experiment
from pblrl_jax.config import Config

SETTINGS = {
    # The authors' published PB-LRL reference protocol (their logs: PB-LRL 41.8 +- 12.0,
    # single-task 19.7, MAML 20.1 mean training return over 2000 tasks).
    "goal-0.1-N50": ("cartpole-goal", {"s": 0.1}, 50),
    # name: (env, env_kwargs, N) as in the paper's captions (Fig 2a, 2b, 3a, 3b).
    "goal-0.1": ("cartpole-goal", {"s": 0.1}, 25),
    "goal-0.5": ("cartpole-goal", {"s": 0.5}, 50),
    # CartPole-Mass, the authors' reading m_c = 1.0 + s N(0, 1), s in {0.5, 1.0}.
    "mass-0.5": ("cartpole-mass", {"mean": 1.0, "std": 0.5}, 50),
    "mass-1.0": ("cartpole-mass", {"mean": 1.0, "std": 1.0}, 50),
}
METHODS = ("pblrl", "maml", "single_task")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--tasks", type=int, default=2000)
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    ap.add_argument("--out", default=None, help="markdown table file (and a .json beside it)")
    a = ap.parse_args()

    rows = []
    header = ("| setting | N | method | return, all tasks | return, last 200 | wall s |\n"
              "|---|---|---|---|---|---|")
    print(header, flush=True)
    for name in a.settings:
        env, kw, n = SETTINGS[name]
        for method in a.methods:
            c = Config(env=env, env_kwargs=kw, N=n, method=method)
            t0 = time.perf_counter()
            res = experiment.run(c, n_seeds=a.seeds, n_tasks=a.tasks, chunk_size=min(500, a.tasks))
            wall = time.perf_counter() - t0
            r = experiment.task_returns(res.metrics)
            w = min(200, a.tasks)
            all_s, last_s = r.mean(1), r[:, -w:].mean(1)
            row = dict(setting=name, env=env, env_kwargs=kw, N=n, method=method,
                       seeds=a.seeds, tasks=a.tasks,
                       all_mean=float(all_s.mean()), all_std=float(all_s.std()),
                       last_mean=float(last_s.mean()), last_std=float(last_s.std()), wall_s=wall)
            rows.append(row)
            print(f"| {name} | {n} | {method} | {row['all_mean']:.1f} +- {row['all_std']:.1f} | "
                  f"{row['last_mean']:.1f} +- {row['last_std']:.1f} | {wall:.0f} |", flush=True)
            if a.out:  # rewritten after every row, so an interrupted sweep keeps what it made
                _write(a, header, rows)


def _write(a, header, rows) -> None:
    if True:
        os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
        with open(a.out, "w") as f:
            f.write(f"{a.seeds} seeds x {a.tasks} tasks, defaults of pblrl_jax.config.Config\n\n")
            f.write(header + "\n")
            for row in rows:
                f.write(f"| {row['setting']} | {row['N']} | {row['method']} | "
                        f"{row['all_mean']:.1f} +- {row['all_std']:.1f} | "
                        f"{row['last_mean']:.1f} +- {row['last_std']:.1f} | {row['wall_s']:.0f} |\n")
        with open(os.path.splitext(a.out)[0] + ".json", "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
