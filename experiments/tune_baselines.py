"""An even-handed comparison: every method tuned with the same budget, then reported on fresh seeds.

Protocol (docs/RESULTS.md, "Tuned with equal budgets"):
  1. For each setting and method, 9 points over the method's own step sizes:
       pblrl        alpha in {0.001, 0.003, 0.01} x beta in {0.01, 0.03, 0.1}
       single_task  alpha in {0.0003, 0.001, 0.002, 0.003, 0.005, 0.01, 0.02, 0.03, 0.1}
       maml, maml_dice, maml_lvc (MAML's three estimators)
                    beta in {0.003, 0.01, 0.03}, maml_lr in {0.03, 0.1, 0.3} and the
                    fine-tuning alpha in {0.003, 0.01, 0.03}: three axes of three levels in
                    9 points, an L9 orthogonal array (`orthogonal_array`): every pair of axes
                    meets in all 9 of its level pairs once, each level of each axis 3 times
                    (the full 27-point grid would give MAML three times the others' budget).
  2. Each grid runs with `pblrl sweep` on TUNING seeds: root seed 1000, ids 0..S-1, whose streams
     are disjoint from the reporting seeds' (root 0), for the full task budget.
  3. The best point by mean return over all tasks is run with `pblrl run` on 10 fresh seeds
     (root 0, ids 0..9) and reported: return over all tasks and the last 200, mean +- std with
     the 95% bootstrap interval of the mean and the IQM with its interval (`pblrl_jax.core.intervals`),
     and per setting PB-LRL's probability of improvement over each other method.
Settings: CartPole-Goal s = 0.1 (N = 25, Fig 2a) and s = 0.5 (N = 50, Fig 2b). Every step
writes its own directory under OUT and is skipped when finished, so an interrupted table
continues where it stopped. Two settings run side by side (one process each: one per core).

    python experiments/tune_baselines.py --out runs/tuned                 # the full protocol
    python experiments/tune_baselines.py --out /tmp/t --tasks 100 --tune-seeds 1 --report-seeds 2
    python experiments/tune_baselines.py --out runs/tuned --chosen docs/results_tuned.json

`--chosen FILE` skips step 1-2: it takes each row's chosen point and tuning returns from an
earlier table's .json and runs (or reuses) only the reporting runs, about a third of the cost.
"""

from __future__ import annotations

import argparse
import json
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from pblrl_command import pblrl, write_table
from figure_results import cell, poi_cell

HERE = os.path.dirname(os.path.abspath(__file__))
CONFIG = os.path.join(HERE, "tuning.yaml")
SETTINGS = {"goal-0.1": ["env_kwargs.s=0.1", "N=25"], "goal-0.5": ["env_kwargs.s=0.5", "N=50"]}
TUNING_ROOT_SEED = 1000


def orthogonal_array(a: dict) -> list:
    """The L9(3^3) design over three axes {key: [3 levels]}: point (i, j, (i + j) mod 3) for
    i, j in 0..2, so that any two axes take each of their 9 level pairs exactly once."""
    (ka, la), (kb, lb), (kc, lc) = a.items()
    if not len(la) == len(lb) == len(lc) == 3:
        raise ValueError(f"an L9 design needs 3 levels per axis, got {a}")
    return [{ka: la[i], kb: lb[j], kc: lc[(i + j) % 3]} for i in range(3) for j in range(3)]


MAML_DESIGN = orthogonal_array({"beta": [0.003, 0.01, 0.03], "maml_lr": [0.03, 0.1, 0.3],
                                "alpha": [0.003, 0.01, 0.03]})
# method -> (its --set settings, its 9 points: --grid axes or a list of points)
METHODS = {
    "pblrl": (["method=pblrl"], ["alpha=0.001,0.003,0.01", "beta=0.01,0.03,0.1"]),
    "single_task": (["method=single_task"],
                    ["alpha=0.0003,0.001,0.002,0.003,0.005,0.01,0.02,0.03,0.1"]),
    "maml": (["method=maml"], MAML_DESIGN),
    "maml_dice": (["method=maml", "maml_estimator=dice"], MAML_DESIGN),
    "maml_lvc": (["method=maml", "maml_estimator=lvc"], MAML_DESIGN),
}


def design_args(grid) -> list:
    """`pblrl sweep` arguments for a method's 9 points: --grid axes (a full grid) or a `sweep:`
    list of points (a design), given inline as YAML."""
    if isinstance(grid[0], str):
        return [a for g in grid for a in ("--grid", g)]
    return ["--set", "sweep=" + json.dumps(grid)]


def returns(run_dir: str) -> np.ndarray:
    from pblrl_jax.runs import metrics_store
    from pblrl_jax.core.metrics import task_returns

    m, _ = metrics_store.load_metrics(run_dir)
    return task_returns(m)


def chosen_points(path: str) -> dict:
    """{(setting, method): (best point, {point: tuning return})} of an earlier table's .json."""
    try:
        rows = json.load(open(path))
        return {(r["setting"], r["method"]): (r["best"], r["grid"]) for r in rows}
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SystemExit(f"--chosen {path}: not a tune_baselines .json ({e})") from None


def tune(setting: str, method: str, a) -> dict:
    """{point: tuning return} of the method's 9 points (`pblrl sweep`, skipped when done)."""
    sets, grid = METHODS[method]
    base = SETTINGS[setting] + sets
    tune_dir = os.path.join(a.out, setting, method, "tuning")
    if not os.path.isfile(os.path.join(tune_dir, "sweep_done")):
        args = ["sweep", CONFIG, "--out", tune_dir, "--seeds", str(a.tune_seeds), "--tasks",
                str(a.tasks), "--quiet", "--no-plot", "--overwrite",
                "--set", f"seed={TUNING_ROOT_SEED}"]
        for s in base:
            args += ["--set", s]
        pblrl(*args, *design_args(grid))
        open(os.path.join(tune_dir, "sweep_done"), "w").write("ok\n")
    points = {}
    for name in sorted(os.listdir(tune_dir)):
        d = os.path.join(tune_dir, name)
        if os.path.isfile(os.path.join(d, "summary.json")):
            points[name] = float(returns(d).mean())
    return points


def tune_and_report(setting: str, method: str, a, chosen=None) -> dict:
    sets, _ = METHODS[method]
    base = SETTINGS[setting] + sets
    if chosen is not None:
        if (setting, method) not in chosen:
            raise SystemExit(f"--chosen {a.chosen}: no row for {setting} {method}")
        best, points = chosen[setting, method]
    else:
        points = tune(setting, method, a)
        best = max(points, key=points.get)
    report = os.path.join(a.out, setting, method, "report")
    if not os.path.isfile(os.path.join(report, "summary.json")):
        if os.path.isdir(os.path.join(report, "checkpoints")):
            pblrl("resume", report, "--quiet", "--no-plot")
        else:
            args = ["run", CONFIG, "--out", report, "--seeds", str(a.report_seeds), "--tasks",
                    str(a.tasks), "--quiet", "--no-plot", "--overwrite"]
            for s in base + best.split(","):
                args += ["--set", s]
            pblrl(*args)
    r = returns(report)
    w = min(200, r.shape[1])
    s = json.load(open(os.path.join(report, "summary.json")))
    return dict(setting=setting, method=method, best=best, grid=points,
                tuning_return_best=points[best],
                return_all=[float(r.mean(1).mean()), float(r.mean(1).std())],
                return_last_200=[float(r[:, -w:].mean(1).mean()), float(r[:, -w:].mean(1).std())],
                return_all_seeds=r.mean(1).tolist(), return_last_200_seeds=r[:, -w:].mean(1).tolist(),
                chosen_from=a.chosen, report_seeds=r.shape[0], tasks=r.shape[1], report_wall_s=s["wall_s"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/tuned")
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    ap.add_argument("--tasks", type=int, default=2000)
    ap.add_argument("--tune-seeds", type=int, default=2)
    ap.add_argument("--report-seeds", type=int, default=10)
    ap.add_argument("--chosen", metavar="FILE",
                    help="an earlier table's .json: report its chosen points, skip the tuning")
    a = ap.parse_args()
    chosen = None if a.chosen is None else chosen_points(a.chosen)

    def one_setting(setting):
        return [tune_and_report(setting, m, a, chosen) for m in a.methods]

    with ThreadPoolExecutor(max_workers=2) as pool:
        rows = [r for part in pool.map(one_setting, a.settings) for r in part]
    write_table(a.out, "tuned", table(rows), rows)


def table(rows: list) -> str:
    """The markdown table (intervals over the reporting seeds), then PB-LRL's probability of
    improvement over each other method of its setting."""
    lines = ["| setting | method | chosen point (of 9) | tuning return (seeds 1000+) | "
             "return, all tasks | return, last 200 |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['setting']} | {r['method']} | {r['best']} | "
                     f"{r['tuning_return_best']:.1f} | {cell(r['return_all_seeds'], 1)} | "
                     f"{cell(r['return_last_200_seeds'], 1)} |")
    ref = {r["setting"]: r for r in rows if r["method"] == "pblrl"}
    others = [r for r in rows if r["method"] != "pblrl" and r["setting"] in ref]
    if others:
        lines += ["", "Probability of improvement of PB-LRL over each method, P(X_pblrl > X_other)"
                      " + P(=)/2 over the seed pairs [95% bootstrap interval]:", "",
                  "| setting | over | return, all tasks | last 200 |", "|---|---|---|---|"]
        for r in others:
            cells = [poi_cell(ref[r["setting"]][key], r[key])
                     for key in ("return_all_seeds", "return_last_200_seeds")]
            lines.append(f"| {r['setting']} | {r['method']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
