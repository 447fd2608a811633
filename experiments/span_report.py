"""Span certificates of certified PB-LRL runs as a markdown table and a figure.

Reads each run directory's `certificate.json` (written by `pblrl certify DIR`) and writes, per
seed, the best span certificate (its length, the task its prior was fixed before, KL, sample
bound), the held-out cost of the same distribution and the bound's ratio to it, the
one-window posterior bound beside it, and every candidate; then the figure of bound against
span length (`plotting.plot_spans`).

    pblrl certify runs/protocol --tasks 1000
    python experiments/span_report.py runs/protocol --title "CartPole-Goal protocol" \\
        --out docs/results_spans_cartpole.md --figure docs/img/spans_cartpole.png
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from pblrl_jax.viz import plotting

from pblrl_jax.runs import rundir


def table(run_dir: str, title: str) -> str:
    cert = rundir.read_json(os.path.join(run_dir, rundir.CERTIFICATE_FILE))
    seeds = cert["seeds"]
    if "span_candidates" not in seeds[0]:
        raise SystemExit(f"{run_dir}: its certificate has no span certificates "
                         "(certify it with --span auto)")
    s0 = seeds[0]
    # Certificates written before span_episodes existed ran cost_episodes episodes per theta.
    episodes = s0.get("span_episodes_per_sample") or rundir.read_spec(run_dir).config.cost_episodes
    lines = [f"### {title}", "",
             f"`{os.path.basename(os.path.normpath(run_dir))}`: {s0['span_tasks_trained']} tasks "
             f"trained, N = {s0['window_tasks']}, delta = {cert['delta']:g} per seed "
             f"(span confidence {s0['span_confidence']:g}, split over "
             f"{len(s0['span_candidates'])} declared lengths), L = "
             f"{s0['span_samples_per_task']} thetas per span task x E = {episodes} episodes each, "
             f"{cert['heldout_tasks']} "
             f"held-out tasks, certify {cert['seconds']:.0f} s"
             + (f"; joint over {cert['joint_seeds']} seeds: all hold with probability "
                f"{cert['joint_confidence']:g}" if cert.get("joint_seeds", 1) > 1 else ""),
             "",
             "| seed | span bound | span n | prior fixed before task | KL (nats) | sample bound "
             "| held-out cost of P_{k+1} | bound / held-out | guaranteed return | one-window bound "
             "| initial cost | verdict | n: bound |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    ratios = []
    for s in seeds:
        ratio = s["span_bound"] / max(s["posterior_heldout_cost"], 1e-12)
        ratios.append(ratio)
        cands = ", ".join(f"{r['tasks']}: {r['bound']:.3f}" if r["available"] else
                          f"{r['tasks']}: n/a" for r in s["span_candidates"])
        init = "" if s.get("initial_cost") is None else f"{s['initial_cost']:.3f}"
        lines.append(
            f"| {s['seed']} | {s['span_bound']:.4f} | {s['span_tasks']} | {s['span_start']} | "
            f"{s['span_kl']:.2f} | {s['span_sample_bound']:.4f} | "
            f"{s['posterior_heldout_cost']:.4f} | {ratio:.2f} | "
            f"{s['span_return_guarantee']:.4g} | {s['posterior_bound']:.4f} | {init} | "
            f"{'VACUOUS' if s['span_vacuous'] else 'certified'} | {cands} |")
    b = np.array([s["span_bound"] for s in seeds])
    lines += ["", f"Span bound {b.min():.3f}-{b.max():.3f} (mean {b.mean():.3f}) over "
                  f"{len(seeds)} seeds, {ratios and min(ratios):.2f}-{max(ratios):.2f}x the "
                  f"held-out cost; non-vacuous on "
                  f"{sum(not s['span_vacuous'] for s in seeds)} of {len(seeds)}; the one-window "
                  f"bound {min(s['posterior_bound'] for s in seeds):.3f}-"
                  f"{max(s['posterior_bound'] for s in seeds):.3f}.", ""]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dirs", nargs="+", metavar="DIR", help="certified PB-LRL run directories")
    ap.add_argument("--title", action="append", help="a heading per DIR (default: its name)")
    ap.add_argument("--out", help="markdown file (default: print)")
    ap.add_argument("--figure", help="PNG of bound against span length")
    a = ap.parse_args()
    titles = a.title or [os.path.basename(os.path.normpath(d)) for d in a.dirs]
    if len(titles) != len(a.dirs):
        raise SystemExit(f"give one --title per DIR ({len(a.dirs)}), got {len(titles)}")
    text = "\n".join(table(d, t) for d, t in zip(a.dirs, titles))
    if a.out:
        with open(a.out, "w") as f:
            f.write(text)
    else:
        print(text)
    if a.figure:
        runs = [(t, rundir.read_json(os.path.join(d, rundir.CERTIFICATE_FILE)))
                for d, t in zip(a.dirs, titles)]
        plotting.plot_spans(runs, a.figure, "; ".join(titles))


if __name__ == "__main__":
    main()
