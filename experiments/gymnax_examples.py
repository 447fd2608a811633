"""gymnax environments as lifelong task families from a config alone: the worked examples.

Runs experiments/gymnax_{pendulum,acrobot,spaceinvaders}.yaml (all three methods each, the
files' small budget unless --seeds / --tasks say otherwise) with `pblrl run` into
OUT/<example>/<method> (checkpointed; a finished run is read, not rerun), and writes
OUT/gymnax_examples.md / .json: per example and method, the mean per-task training return
over all tasks and over the last 20% (mean +- std over seeds [95% bootstrap interval of the
mean]; IQM [its interval], `pblrl_jax.core.intervals`), the run's wall seconds, and per example the
probability of improvement of PB-LRL over each baseline. The .json keeps the per-seed values.

    python experiments/gymnax_examples.py --out runs/gymnax
    python experiments/gymnax_examples.py --out /tmp/gx --seeds 1 --tasks 10   # a quick look
"""

from __future__ import annotations

import argparse
import json
import os

from figure_results import cell, poi_cell
from pblrl_command import pblrl, write_table

HERE = os.path.dirname(os.path.abspath(__file__))
EXAMPLES = ("pendulum", "acrobot", "spaceinvaders")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/gymnax")
    ap.add_argument("--examples", nargs="+", default=list(EXAMPLES), choices=EXAMPLES)
    ap.add_argument("--seeds", type=int)
    ap.add_argument("--tasks", type=int)
    ap.add_argument("--seed-groups", type=int, default=1)
    a = ap.parse_args()

    from pblrl_jax.runs import metrics_store, rundir
    from pblrl_jax.core.metrics import task_returns

    rows = []
    for ex in a.examples:
        out = os.path.join(a.out, ex)
        cfg = os.path.join(HERE, f"gymnax_{ex}.yaml")
        if not all(os.path.isfile(os.path.join(out, m, "summary.json"))
                   for m in ("pblrl", "single_task", "maml")):
            if os.path.isdir(out):
                pblrl("resume", out, "--quiet")
            else:
                args = ["run", cfg, "--out", out, "--quiet", "--no-plot", "--seed-groups",
                        str(a.seed_groups)]
                for flag, v in (("--seeds", a.seeds), ("--tasks", a.tasks)):
                    if v is not None:
                        args += [flag, str(v)]
                pblrl(*args)
        for method in ("pblrl", "single_task", "maml"):
            run = os.path.join(out, method)
            m, done = metrics_store.load_metrics(run)
            r = task_returns(m)
            tail = max(1, done // 5)
            s = json.load(open(os.path.join(run, "summary.json")))
            cfg_map = rundir.read_config_mapping(run)
            per_all, per_tail = r.mean(1), r[:, -tail:].mean(1)
            rows.append(dict(
                example=ex, env=cfg_map["env"], method=method, seeds=r.shape[0], tasks=done,
                return_all=[float(per_all.mean()), float(per_all.std())],
                return_last_20pct=[float(per_tail.mean()), float(per_tail.std())],
                return_all_per_seed=per_all.tolist(), return_last_20pct_per_seed=per_tail.tolist(),
                wall_s=s["wall_s"], compile_s=s["compile_s"]))

    lines = ["| example | env | method | seeds x tasks | return, all tasks | return, last 20% "
             "| wall s (compile) |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['example']} | {r['env']} | {r['method']} | {r['seeds']} x "
                     f"{r['tasks']} | {cell(r['return_all_per_seed'], 1)} | "
                     f"{cell(r['return_last_20pct_per_seed'], 1)} | "
                     f"{r['wall_s']:.0f} ({r['compile_s']:.0f}) |")
    lines += ["", "Probability of improvement of PB-LRL (P(X_PB-LRL > X_other) + P(=)/2 over seed "
              "pairs [95% bootstrap interval]; 0.5 = no difference):", "",
              "| example | over | all tasks | last 20% |", "|---|---|---|---|"]
    for ex in a.examples:
        here = {r["method"]: r for r in rows if r["example"] == ex}
        for m in ("single_task", "maml"):
            cells = [poi_cell(here["pblrl"][key], here[m][key])
                     for key in ("return_all_per_seed", "return_last_20pct_per_seed")]
            lines.append(f"| {ex} | {m} | " + " | ".join(cells) + " |")
    write_table(a.out, "gymnax_examples", "\n".join(lines), rows)


if __name__ == "__main__":
    main()
