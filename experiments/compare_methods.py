"""PB-LRL against single-task VPG and MAML on the CartPole settings of the paper (Figs 2-3).

For each setting and method: S seeds x T tasks through the same jitted loop; prints and writes a
markdown table of the mean per-task training return (mean over all of a task's episodes) over
all tasks and over the last 200 tasks: mean +- std across seeds with the 95% bootstrap interval
of the mean, the IQM with its interval (`pblrl_jax.core.intervals`), wall time; then per setting the
probability of improvement of PB-LRL over each baseline. The .json beside the table keeps the
per-seed values.

    python experiments/compare_methods.py --seeds 10 --tasks 2000 --out docs/results_methods.md
    python experiments/compare_methods.py --seeds 2 --tasks 100 --settings goal-0.1   # quick look
"""

from __future__ import annotations

import argparse
import json
import os
import time

from pblrl_jax.runs import experiment
from pblrl_jax.core.config import Config
from pblrl_jax.core.policy import KERNELS
from figure_results import cell, poi_cell
from pblrl_jax.runs.seed_groups import parse as seed_groups_value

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
    ap.add_argument("--kernels", default="fast", choices=list(KERNELS),
                    help="policy kernels (default fast: what docs/results_methods.md was made with; "
                         "closed, the library's default since, is faster with learning that "
                         "matches within seed noise)")
    ap.add_argument("--seed-groups", default="auto", type=_groups,
                    help="seed groups per run, as `pblrl run --seed-groups` (default %(default)s: "
                         "groups of ~5 seeds, one per core at least; 1: one call, the Python "
                         "API's default)")
    a = ap.parse_args()

    rows = []
    header = ("| setting | N | method | return, all tasks: mean +- std [95% CI]; IQM [95% CI] "
              "| last 200 | wall s |\n|---|---|---|---|---|---|")
    print(header, flush=True)
    for name in a.settings:
        env, kw, n = SETTINGS[name]
        for method in a.methods:
            c = Config(env=env, env_kwargs=kw, N=n, method=method, kernels=a.kernels)
            t0 = time.perf_counter()
            res = experiment.run(c, n_seeds=a.seeds, n_tasks=a.tasks, chunk_size=min(500, a.tasks),
                                 seed_groups=a.seed_groups)
            wall = time.perf_counter() - t0
            r = experiment.task_returns(res.metrics)
            w = min(200, a.tasks)
            all_s, last_s = r.mean(1), r[:, -w:].mean(1)
            row = dict(setting=name, env=env, env_kwargs=kw, N=n, method=method,
                       seeds=a.seeds, tasks=a.tasks, kernels=c.kernels,
                       seed_groups=a.seed_groups,
                       all_mean=float(all_s.mean()), all_std=float(all_s.std()),
                       last_mean=float(last_s.mean()), last_std=float(last_s.std()), wall_s=wall,
                       return_all=all_s.tolist(), return_last200=last_s.tolist())
            rows.append(row)
            print(_row(row), flush=True)
            if a.out:  # rewritten after every row, so an interrupted sweep keeps what it made
                _write(a, header, rows)


def _groups(v: str):
    """`--seed-groups`: "auto" or an integer >= 1 (`yaml_config.seed_groups_value`)."""
    g = seed_groups_value(v)
    if g is None:
        raise argparse.ArgumentTypeError(f"--seed-groups {v!r}; allowed: auto or an integer >= 1")
    return g


def _cell(v) -> str:
    return cell(v, 1)


def _row(row) -> str:
    return (f"| {row['setting']} | {row['N']} | {row['method']} | {_cell(row['return_all'])} | "
            f"{_cell(row['return_last200'])} | {row['wall_s']:.0f} |")


def improvement_table(rows) -> str:
    """Per setting, P(X_pblrl > X_baseline) + P(=)/2 over seed pairs, with its 95% interval."""
    lines = ["| setting | PB-LRL over | all tasks | last 200 |", "|---|---|---|---|"]
    for setting in dict.fromkeys(r["setting"] for r in rows):
        here = {r["method"]: r for r in rows if r["setting"] == setting}
        if "pblrl" not in here:
            continue
        for m, r in here.items():
            if m == "pblrl":
                continue
            cells = [poi_cell(here["pblrl"][key], r[key])
                     for key in ("return_all", "return_last200")]
            lines.append(f"| {setting} | {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines) if len(lines) > 2 else ""


def _write(a, header, rows) -> None:
    os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
    with open(a.out, "w") as f:
        f.write(f"{a.seeds} seeds x {a.tasks} tasks, defaults of pblrl_jax.core.config.Config "
                f"(kernels {a.kernels}), seed groups {a.seed_groups}\n\n")
        f.write(header + "\n")
        for row in rows:
            f.write(_row(row) + "\n")
        imp = improvement_table(rows)
        if imp:
            f.write("\nProbability of improvement (P(X_PB-LRL > X_baseline) + P(=)/2 over seed "
                    "pairs [95% bootstrap interval]; 0.5 = no difference):\n\n" + imp + "\n")
    with open(os.path.splitext(a.out)[0] + ".json", "w") as f:
        json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
