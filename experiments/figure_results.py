"""A paper figure's runs as a results file, a markdown table and a plot.

For each NAME=DIR (a `pblrl run` directory, finished or not), per seed: the mean task return
over all tasks done, over the first 200 and over the last 200 (a task's return is the mean over
its cost and fine-tuning episodes, `metrics.task_returns`), and the run's seconds (running plus
compiling, from progress.json). Writes

- `--json`: {NAME: {"seeds": S, "tasks": T, "return_all": [per seed], "return_first200": [...],
  "return_last200": [...], "seconds": s, "finished": bool}}, T the tasks done so far;
- `--md`: the table, mean +- std over seeds and a 95% percentile-bootstrap interval of the mean
  (`intervals.interval`: 10,000 resamples of the seeds, numpy, seed 0);
- `--common`: every run cut to the tasks all of them have done (runs in progress compared on
  the same tasks);
- `--plot`: `pblrl plot` of all the runs together, each labelled by its NAME (mean and the 95%
  bootstrap interval of the mean over seeds at each task).

    python experiments/figure_results.py pblrl=runs/fig5/pblrl single_task=runs/fig5/single_task \\
        maml=runs/fig5/maml --json docs/results_fig5.json --md docs/results_fig5.md \\
        --plot docs/img/fig5_returns.png --title "Fig 5: Swimmer-Vel, N = 25"
    python experiments/figure_results.py N=25=runs/fig5/pblrl N=50=runs/fig6c/N=50 \
        N=100=runs/fig6c/N=100 --json docs/results_fig6c.json --md docs/results_fig6c.md \
        --plot docs/img/fig6c_returns.png --title "Fig 6(c): Swimmer-Vel, PB-LRL"
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

from pblrl_jax.viz import plotting

from pblrl_jax.runs import metrics_store, rundir
from pblrl_jax.core.intervals import interval, probability_of_improvement
from pblrl_jax.core.metrics import task_returns


def run_result(run_dir: str, tasks: int | None = None) -> dict:
    """One run's per-seed figures over its tasks done, or over its first `tasks` of them."""
    m, done = metrics_store.load_metrics(run_dir)
    if done == 0:
        raise SystemExit(f"{run_dir}: no metrics yet")
    ret = task_returns(m)  # [S, T]
    prog = rundir.read_progress(run_dir)
    finished = prog.get("status") == "finished" and done == prog.get("tasks")
    if tasks is not None:
        ret, done = ret[:, :tasks], min(done, tasks)
    return {"seeds": int(ret.shape[0]), "tasks": int(done),
            "return_all": ret.mean(axis=1).tolist(),
            "return_first200": ret[:, :200].mean(axis=1).tolist(),
            "return_last200": ret[:, -200:].mean(axis=1).tolist(),
            "seconds": float(prog.get("run_s", 0.0)) + float(prog.get("compile_s", 0.0)),
            "finished": finished,
            "tasks_planned": int(prog.get("tasks", done)),
            "episodes_per_task": int(sum(m[k].shape[2] for k in ("cost_returns",
                                                                  "finetune_returns") if k in m))}


def cell(values, digits: int = 2) -> str:
    """A table cell over seeds: "mean +- std [95% interval of the mean]; IQM [95% interval]"."""
    iv, v = interval(values), np.asarray(values)
    (lo, hi), (qlo, qhi) = iv["mean_ci95"], iv["iqm_ci95"]
    f = f"{{:.{digits}f}}".format
    return (f"{f(v.mean())} +- {f(v.std())} [{f(lo)}, {f(hi)}]; "
            f"IQM {f(iv['iqm'])} [{f(qlo)}, {f(qhi)}]")


def poi_cell(a, b) -> str:
    """A table cell "p [95% interval]": the probability of improvement of per-seed values `a`
    over `b` (`intervals.probability_of_improvement`)."""
    p = probability_of_improvement(a, b)
    return f"{p['p']:.2f} [{p['ci95'][0]:.2f}, {p['ci95'][1]:.2f}]"


def table(results: dict, title: str, reference: str | None = None) -> str:
    """The markdown table: per run, `cell` over seeds; then the probability that `reference`
    (default: the first run) improves on each other run, P(X_ref > X_other) over seed pairs
    with its 95% interval."""
    episodes = {r.get("episodes_per_task") for r in results.values()} - {None}
    per = f"the mean over its {episodes.pop()} episodes" if len(episodes) == 1 else \
        "the mean over its episodes"
    lines = [f"### {title}", "",
             "mean +- std over seeds [95% bootstrap interval of the mean]; IQM (interquartile "
             f"mean) [95% bootstrap interval]; a task's return is {per}", "",
             "| run | seeds x tasks | return, all tasks | first 200 | last 200 | seconds |",
             "|---|---|---|---|---|---|"]
    for name, r in results.items():
        done = (f" (of {r['tasks_planned']}: unfinished)" if not r["finished"] else
                f" (first {r['tasks']} of {r['tasks_planned']})" if r["tasks"] < r["tasks_planned"]
                else "")
        lines.append(f"| {name} | {r['seeds']} x {r['tasks']}{done} | {cell(r['return_all'])} | "
                     f"{cell(r['return_first200'])} | {cell(r['return_last200'])} | "
                     f"{r['seconds']:.0f} |")
    ref = reference or next(iter(results))
    others = [n for n in results if n != ref]
    if others:
        lines += ["", f"Probability of improvement of {ref} over each run (P(X_{ref} > X_other) "
                      "+ P(=)/2 over seed pairs [95% bootstrap interval]; 0.5 = no difference):",
                  "", "| over | return, all tasks | first 200 | last 200 |", "|---|---|---|---|"]
        for n in others:
            cells = [poi_cell(results[ref][key], results[n][key])
                     for key in ("return_all", "return_first200", "return_last200")]
            lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", metavar="NAME=DIR")
    ap.add_argument("--json")
    ap.add_argument("--md")
    ap.add_argument("--plot")
    ap.add_argument("--title", default="results")
    ap.add_argument("--reference", help="the run whose probability of improvement over each "
                                        "other is reported (default: the first NAME)")
    ap.add_argument("--common", action="store_true",
                    help="cut every run to the tasks all of them have done (runs in progress "
                         "compared on the same tasks; the plot keeps every task)")
    a = ap.parse_args()
    pairs = []
    for item in a.runs:
        # Both sides may hold "=" ("N=25=runs/fig6c/N=25"): NAME ends at the first "=" whose
        # right side is a directory.
        cuts = [i for i, ch in enumerate(item) if ch == "="]
        split = next(((item[:i], item[i + 1:]) for i in cuts
                      if i > 0 and os.path.isdir(item[i + 1:])), None)
        if split is None:
            raise SystemExit(f"{item!r}: expected NAME=DIR with DIR a run directory")
        pairs.append(split)
    common = None
    if a.common:
        common = min(metrics_store.load_metrics(d)[1] for _, d in pairs)
    results = {name: run_result(d, common) for name, d in pairs}
    if a.json:
        with open(a.json, "w") as f:
            json.dump(results, f, indent=1)
    if a.reference is not None and a.reference not in results:
        raise SystemExit(f"--reference {a.reference!r}: not one of {list(results)}")
    text = table(results, a.title, a.reference)
    if a.md:
        with open(a.md, "w") as f:
            f.write(text)
    print(text)
    if a.plot:
        plotting.plot_dirs([d for _, d in pairs], out=a.plot, title=a.title,
                           names=[n for n, _ in pairs])


if __name__ == "__main__":
    main()
