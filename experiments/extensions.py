"""The paper's two open problems measured: adaptive N and importance-sampled meta steps.

For each setting: fixed N in {25, 50, 100}, adaptive N (`adaptive_n`, told nothing about which
fixed N is best), then meta_steps in {3, 10} at the best fixed N (by return over all tasks; its
meta_steps = 1 row is that fixed-N run), and for --small-step settings meta_steps in {1, 10}
at a 10x smaller meta step (beta = 0.003), where the importance weights stay usable. Every row is a `pblrl run` into OUT/<setting>/<row>
(checkpointed: an interrupted table continues where it stopped, `pblrl resume` for a run cut
short), then `pblrl certify --json` of its last window. Writes OUT/extensions.md and .json and
prints the table: return over all tasks, the first 500 and the last 200 (mean +- std over
seeds), the learned distribution's certified bound (posterior_bound, mean +- std), the mean
window N, the mean ESS / n after the exact step and the meta steps taken, wall seconds.

    python experiments/extensions.py --out runs/extensions               # the full table
    python experiments/extensions.py --seeds 2 --tasks 200 --out /tmp/ext --settings goal-0.1
    python experiments/extensions.py --settings lunar --out runs/extensions   # LunarLander-Goal
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from pblrl_command import pblrl, write_table

HERE = os.path.dirname(os.path.abspath(__file__))
ADAPTIVE = ["adaptive_n.n_min=10", "adaptive_n.n_max=100"]
# name: (experiment file, --set overrides of the setting, rows of (label, overrides) or None
# for the default rows).
SETTINGS = {
    "goal-0.1": ("extensions.yaml", ["env_kwargs.s=0.1"], None),
    "goal-0.5": ("extensions.yaml", ["env_kwargs.s=0.5"], None),
    # LunarLander-Goal (Fig 4's setting, sparse cost): adaptive N beside the paper's N = 50.
    "lunar": ("fig4.yaml", ["method=pblrl"],
              [("N=50", ["N=50"]), ("adaptive", ADAPTIVE)]),
}
FIXED = (25, 50, 100)
META_STEPS = (3, 10)
SMALL_BETA = 0.003


def run_row(cfg: str, sets: list, out: str, seeds: int, tasks: int, groups: int) -> float:
    """Runs (or resumes, or skips when finished) one row; returns its wall seconds."""
    t0 = time.perf_counter()
    if os.path.isfile(os.path.join(out, "summary.json")):
        return json.load(open(os.path.join(out, "summary.json")))["wall_s"]
    if os.path.isdir(os.path.join(out, "checkpoints")):
        pblrl("resume", out, "--quiet")
    else:
        args = ["run", os.path.join(HERE, cfg), "--out", out, "--seeds", str(seeds),
                "--tasks", str(tasks), "--seed-groups", str(groups), "--quiet", "--no-plot"]
        for s in sets:
            args += ["--set", s]
        pblrl(*args)
    return time.perf_counter() - t0


def summarise(out: str, heldout: int, samples: int) -> dict:
    from pblrl_jax.runs import metrics_store
    from pblrl_jax.core.metrics import task_returns

    m, done = metrics_store.load_metrics(out)
    r = task_returns(m)
    w_first, w_last = min(500, done), min(200, done)
    row = {"tasks": done, "seeds": r.shape[0]}
    for key, v in (("all", r.mean(1)), (f"first_{w_first}", r[:, :w_first].mean(1)),
                   (f"last_{w_last}", r[:, -w_last:].mean(1))):
        row[f"return_{key}"] = [float(v.mean()), float(v.std())]
    if "window_n" in m:
        row["mean_window_n"] = float(np.nanmean(m["window_n"]))
    if "meta_ess_first" in m:
        row["mean_ess_first"] = float(np.nanmean(m["meta_ess_first"]))
        row["mean_steps_taken"] = float(np.nanmean(m["meta_steps_taken"]))
    cached = os.path.join(out, "certificate.json")
    prev = json.load(open(cached)) if os.path.isfile(cached) else None
    if (prev and prev.get("tasks_done") == done and prev.get("heldout_tasks") == heldout
            and prev.get("posterior_samples_per_task") == samples):
        certs = prev["seeds"]  # certified already (an interrupted table run again)
    else:
        certs = json.loads(pblrl("certify", out, "--json", "--tasks", str(heldout),
                                 "--samples", str(samples)))
    b = np.array([c["posterior_bound"] for c in certs])
    row["posterior_bound"] = [float(b.mean()), float(b.std())]
    row["vacuous_seeds"] = int(sum(c["vacuous"] for c in certs))
    row["window_tasks"] = sorted({c["window_tasks"] for c in certs})
    return row


def fmt(v) -> str:
    return f"{v[0]:.1f} +- {v[1]:.1f}"


def table(rows: list) -> str:
    lines = ["| setting | row | return, all | return, first 500 | return, last 200 | "
             "certified bound (last window) | mean N | ESS / n after step 1 | steps taken | "
             "wall s |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        first = next(k for k in r if k.startswith("return_first"))
        last = next(k for k in r if k.startswith("return_last"))
        pb = r["posterior_bound"]
        vac = f" ({r['vacuous_seeds']} vacuous)" if r["vacuous_seeds"] else ""
        n = r.get("mean_window_n", r.get("N"))
        ess = f"{r['mean_ess_first']:.3f}" if "mean_ess_first" in r else "-"
        steps = f"{r['mean_steps_taken']:.2f}" if "mean_steps_taken" in r else "1"
        lines.append(f"| {r['setting']} | {r['row']} | {fmt(r['return_all'])} | "
                     f"{fmt(r[first])} | {fmt(r[last])} | {pb[0]:.3f} +- {pb[1]:.3f}{vac} | "
                     f"{n:.3g} | {ess} | {steps} | {r['wall_s']:.0f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/extensions")
    ap.add_argument("--settings", nargs="+", default=["goal-0.1", "goal-0.5"],
                    choices=list(SETTINGS))
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--tasks", type=int, default=2000)
    ap.add_argument("--lunar-tasks", type=int, default=500)
    ap.add_argument("--heldout", type=int, default=200, help="certify's held-out tasks")
    ap.add_argument("--samples", type=int, default=10, help="certify's thetas per window task")
    ap.add_argument("--seed-groups", type=int, default=2)
    ap.add_argument("--small-step", nargs="*", default=["goal-0.1"],
                    help=f"settings that also get rows at beta = {SMALL_BETA} (meta_steps 1, 10)")
    a = ap.parse_args()

    rows = []
    for name in a.settings:
        cfg, base, fixed_rows = SETTINGS[name]
        tasks = a.lunar_tasks if name == "lunar" else a.tasks
        plan = fixed_rows or [(f"N={n}", [f"N={n}"]) for n in FIXED] + [("adaptive", ADAPTIVE)]

        def do(label, sets):
            out = os.path.join(a.out, name, label)
            wall = run_row(cfg, base + sets, out, a.seeds, tasks,
                           a.seed_groups)
            row = dict(setting=name, row=label, wall_s=wall, dir=out, **summarise(out, a.heldout, a.samples))
            if label.startswith("N="):
                row["N"] = float(label.split("=")[1].split(",")[0])
            rows.append(row)
            print(table([row]).splitlines()[-1], flush=True)
            return row

        done = [do(label, sets) for label, sets in plan]
        if fixed_rows is None:
            best = max((r for r in done if r["row"].startswith("N=")),
                       key=lambda r: r["return_all"][0])
            n = int(best["N"])
            for k in META_STEPS:
                do(f"N={n},meta_steps={k}", [f"N={n}", f"meta_steps={k}"])
            if name in a.small_step:
                # A meta step 10x smaller, where the weights stay usable after the exact step:
                # do the extra steps then carry the learning?
                for k in (1, 10):
                    do(f"N={n},beta={SMALL_BETA:g},meta_steps={k}",
                       [f"N={n}", f"beta={SMALL_BETA}", f"meta_steps={k}"])
    write_table(a.out, "extensions", table(rows), rows)


if __name__ == "__main__":
    main()
