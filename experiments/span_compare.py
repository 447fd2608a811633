"""Span certificates and returns of certified PB-LRL runs side by side, seed by seed.

For runs that differ in one setting (the prior's EMA rate lambda, N, delta), each NAME=DIR a
directory certified with `pblrl certify DIR --span ...`: per seed, the best span certificate
(bound, length n, KL to its prior), the KL to the prior of the longest declared span that fits,
the held-out cost of P_{k+1} and the bound's ratio to it, and the seed's mean task return over
all tasks and over the last 200. Per run, the ranges over seeds, on how many seeds the ratio is
<= --target, and the returns as mean [95% bootstrap interval over seeds]. Seeds are matched by
their id (`rundir.seed_ids`: the same id is the same random stream in every run of one config
family), so each run after the first is also given as paired differences from the first run,
mean [95% bootstrap interval] over the seeds both have.

    python experiments/span_compare.py "lambda=0.5=runs/fig5/pblrl" "lambda=0.05=runs/lam/lam0.05" \\
        --seeds 0:5 --md docs/results_spans_lambda.md --json docs/results_spans_lambda.json
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from pblrl_jax.runs import metrics_store, rundir
from pblrl_jax.core.intervals import interval
from pblrl_jax.core.metrics import task_returns


def parse_seeds(spec: str | None) -> tuple[int, int] | None:
    if spec is None:
        return None
    try:
        a, b = (int(x) for x in spec.split(":"))
    except ValueError:
        raise SystemExit(f"--seeds {spec!r}: expected A:B, two integers") from None
    if not 0 <= a < b:
        raise SystemExit(f"--seeds {spec!r}: need 0 <= A < B")
    return a, b


def run_rows(run_dir: str, seeds: tuple[int, int] | None) -> list[dict]:
    """One dict per certified seed of `run_dir` (in `seeds` = [A, B) if given)."""
    path = os.path.join(run_dir, rundir.CERTIFICATE_FILE)
    if not os.path.exists(path):
        raise SystemExit(f"{run_dir}: no {rundir.CERTIFICATE_FILE} (run `pblrl certify "
                         f"{run_dir} --span ...` first)")
    cert = rundir.read_json(path)
    if "span_candidates" not in cert["seeds"][0]:
        raise SystemExit(f"{run_dir}: its certificate has no span certificates "
                         "(certify it with --span)")
    m, done = metrics_store.load_metrics(run_dir)
    ret = task_returns(m)  # [S, T]
    ids = [int(i) for i in rundir.seed_ids(run_dir, ret.shape[0])]
    config = rundir.read_spec(run_dir).config
    rows = []
    for s in cert["seeds"]:
        sid = int(s["seed"])
        if seeds and not seeds[0] <= sid < seeds[1]:
            continue
        if sid not in ids:
            raise SystemExit(f"{run_dir}: certificate seed {sid} not among the run's seeds {ids}")
        r = ret[ids.index(sid)]
        longest = max((c for c in s["span_candidates"] if c["available"]),
                      key=lambda c: c["tasks"])
        rows.append({
            "seed": sid, "lam": float(config.lam), "N": int(config.N), "tasks": int(done),
            "span_bound": s["span_bound"], "span_tasks": s["span_tasks"],
            "span_start": s["span_start"], "span_kl": s["span_kl"],
            "longest_tasks": longest["tasks"], "longest_start": longest["start"],
            "longest_kl": longest["kl"], "longest_bound": longest["bound"],
            "heldout": s["posterior_heldout_cost"],
            "ratio": s["span_bound"] / max(s["posterior_heldout_cost"], 1e-12),
            "vacuous": bool(s["span_vacuous"]), "initial_cost": s.get("initial_cost"),
            "return_all": float(r.mean()), "return_last200": float(r[-200:].mean()),
        })
    if not rows:
        raise SystemExit(f"{run_dir}: no certified seed in --seeds {seeds[0]}:{seeds[1]}")
    return rows


def _iv(x, digits: int = 2) -> str:
    iv = interval(x)
    lo, hi = iv["mean_ci95"]
    return f"{iv['mean']:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def _range(rows, key, digits: int = 3) -> str:
    v = [r[key] for r in rows]
    return f"{min(v):.{digits}f}-{max(v):.{digits}f}"


def summary(name: str, rows: list[dict], target: float, first: list[dict] | None) -> dict:
    out = {"name": name, "seeds": [r["seed"] for r in rows], "lam": rows[0]["lam"],
           "N": rows[0]["N"], "tasks": rows[0]["tasks"],
           "at_most_target": sum(r["ratio"] <= target for r in rows),
           "non_vacuous": sum(not r["vacuous"] for r in rows),
           "return_all": interval([r["return_all"] for r in rows]),
           "return_last200": interval([r["return_last200"] for r in rows]), "rows": rows}
    if first is not None:
        base = {r["seed"]: r for r in first}
        pair = [(r, base[r["seed"]]) for r in rows if r["seed"] in base]
        if pair:
            out["paired_seeds"] = [r["seed"] for r, _ in pair]
            for key in ("ratio", "span_bound", "longest_kl", "return_all", "return_last200"):
                out[f"diff_{key}"] = interval([r[key] - b[key] for r, b in pair])
    return out


def markdown(summaries: list[dict], target: float) -> str:
    lines = ["| run | lambda | seeds | span bound | bound / held-out | seeds <= "
             f"{target:g}x | non-vacuous | KL to the longest span's prior | return, all tasks "
             "| last 200 |", "|---|---|---|---|---|---|---|---|---|---|"]
    for s in summaries:
        rows = s["rows"]
        lines.append(
            f"| {s['name']} | {s['lam']:g} | {len(rows)} x {s['tasks']} | "
            f"{_range(rows, 'span_bound')} | {_range(rows, 'ratio', 2)}x | "
            f"{s['at_most_target']} of {len(rows)} | {s['non_vacuous']} of {len(rows)} | "
            f"{_range(rows, 'longest_kl', 1)} (n = {rows[0]['longest_tasks']}) | "
            f"{_iv([r['return_all'] for r in rows])} | "
            f"{_iv([r['return_last200'] for r in rows])} |")
    paired = [s for s in summaries if "paired_seeds" in s]
    if paired:
        ref = summaries[0]["name"]
        lines += ["", f"Paired differences from {ref} over the seeds both have, mean [95% "
                      "bootstrap interval over seeds]:", "",
                  "| run | seeds | bound / held-out | span bound | KL to the longest span's "
                  "prior | return, all tasks | last 200 |", "|---|---|---|---|---|---|---|"]
        for s in paired:
            d = {k: s[f"diff_{k}"] for k in ("ratio", "span_bound", "longest_kl", "return_all",
                                             "return_last200")}
            cell = {k: f"{v['mean']:+.3f} [{v['mean_ci95'][0]:+.3f}, {v['mean_ci95'][1]:+.3f}]"
                    for k, v in d.items()}
            lines.append(f"| {s['name']} | {len(s['paired_seeds'])} | {cell['ratio']} | "
                         f"{cell['span_bound']} | {cell['longest_kl']} | {cell['return_all']} | "
                         f"{cell['return_last200']} |")
    lines += ["", "Per seed:", "",
              "| run | seed | span bound | span n | prior fixed before task | KL | KL, longest "
              "span | held-out cost | bound / held-out | return, all tasks | last 200 |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summaries:
        for r in s["rows"]:
            lines.append(
                f"| {s['name']} | {r['seed']} | {r['span_bound']:.4f} | {r['span_tasks']} | "
                f"{r['span_start']} | {r['span_kl']:.2f} | {r['longest_kl']:.2f} | "
                f"{r['heldout']:.4f} | {r['ratio']:.2f} | {r['return_all']:.2f} | "
                f"{r['return_last200']:.2f} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", metavar="NAME=DIR",
                    help="certified run directories; the first is the reference")
    ap.add_argument("--seeds", metavar="A:B", help="only seed ids A..B-1 of every run")
    ap.add_argument("--target", type=float, default=1.6,
                    help="the bound / held-out ratio counted per run (default 1.6)")
    ap.add_argument("--md", help="markdown file (default: print)")
    ap.add_argument("--json", help="JSON file of the same figures")
    a = ap.parse_args()
    seeds = parse_seeds(a.seeds)
    summaries, first = [], None
    for spec in a.runs:
        name, sep, path = spec.rpartition("=")
        if not sep or not name:
            raise SystemExit(f"{spec!r}: expected NAME=DIR")
        rows = run_rows(path, seeds)
        summaries.append(summary(name, rows, a.target, first))
        first = rows if first is None else first
    text = markdown(summaries, a.target)
    if a.md:
        with open(a.md, "w") as f:
            f.write(text)
    else:
        print(text)
    if a.json:
        rundir.write_json(a.json, summaries)  # NaN as null, written atomically


if __name__ == "__main__":
    main()
