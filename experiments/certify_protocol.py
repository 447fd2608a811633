"""Certificates of a trained PB-LRL run (docs/GUARANTEES.md), as a markdown table.

Trains PB-LRL with an experiment file's settings (defaults: CartPole-Goal s = 0.1, N = 50, 10
seeds x 2000 tasks), saves the run, then certifies the final meta update per seed: the learned
distribution P_{k+1} (posterior bound from L fresh thetas on each re-created window task, the
return it guarantees, its held-out cost on M fresh tasks), and beside it the test-set bound and
the training-time PAC-Bayes bound of P_k, the distribution that generated the window.

    python experiments/certify_protocol.py --seeds 10 --tasks 2000 --samples 10 --heldout 1000 \
        --out docs/results_certificates.md
    python experiments/certify_protocol.py --config experiments/fig4.yaml --set method=pblrl \
        --seeds 10 --tasks 500 --out docs/results_certificates_lunar.md
"""

from __future__ import annotations

import argparse
import json
import os
import time

from pblrl_jax.runs import experiment, experiment_file as yaml_config
from pblrl_jax.analysis.certify import certify, initial_cost
from pblrl_jax.core.config import Config
from pblrl_jax.core.loop import make_train


def table(certs: list, head: str) -> str:
    lines = [head, "",
             "| seed | posterior bound B (P_{k+1}) | guaranteed return | held-out cost of P_{k+1} "
             "| held-out < B | test bound of P_k | PAC-Bayes window bound (kl-inv) of P_k | "
             "held-out cost of P_k | steps clipped | verdict |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for x in certs:
        lines.append(
            f"| {x['seed']} | {x['posterior_bound']:.4f} | {x['posterior_return_guarantee']:.4g} "
            f"| {x['posterior_heldout_cost']:.4f} | "
            f"{'yes' if x['posterior_heldout_below'] else 'NO'} | {x['test_bound_pk']:.4f} | "
            f"{x['bound_klinv']:.4f} | {x['heldout_cost']:.4f} | "
            f"{x['clipped_step_fraction']:.2%} | {'VACUOUS' if x['vacuous'] else 'certified'} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", help="experiment YAML (one method: pblrl); default CartPole-Goal "
                                     "s = 0.1, N = 50 with Config's defaults")
    ap.add_argument("--set", dest="overrides", action="extend", nargs="+", default=[])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--tasks", type=int, default=2000)
    ap.add_argument("--chunk", type=int, default=100)
    ap.add_argument("--heldout", type=int, default=1000, help="M held-out tasks per seed")
    ap.add_argument("--samples", type=int, default=10, help="L thetas per window task")
    ap.add_argument("--run-dir", help="also save the trained run here (experiment.save)")
    ap.add_argument("--out", default=None, help="markdown file (and .json beside it)")
    a = ap.parse_args()
    if a.config:
        exp = yaml_config.load(a.config, a.overrides, {"seeds": a.seeds, "tasks": a.tasks})
        if len(exp.runs) != 1:
            raise SystemExit(f"{a.config}: give one method (--set method=pblrl)")
        c = exp.runs[0].config
    else:
        c = Config(env="cartpole-goal", env_kwargs={"s": 0.1}, N=50)
    tr = make_train(c)
    t0 = time.perf_counter()
    res = experiment.run(c, n_seeds=a.seeds, n_tasks=a.tasks, chunk_size=min(a.chunk, a.tasks),
                         trainer=tr)
    t1 = time.perf_counter()
    if a.run_dir:
        experiment.save(res, a.run_dir)
    certs = certify(tr, res.state, n_tasks=a.heldout, samples_per_task=a.samples,
                    initial_cost=initial_cost(res.metrics))
    t2 = time.perf_counter()
    lo, hi = tr.family.return_bounds
    kw = ", ".join(f"{k}={v}" for k, v in c.env_kwargs)
    head = (f"{c.env} ({kw}), N = {c.N}, horizon {c.horizon}, {a.seeds} seeds x {a.tasks} tasks "
            f"(train {t1 - t0:.0f} s), final meta update at task {certs[0]['window_start'] + c.N}"
            f"; L = {a.samples} thetas per window task, M = {a.heldout} held-out tasks per seed "
            f"(certify {t2 - t1:.0f} s), delta = {c.delta} per bound (posterior: probability "
            f">= {1 - 2 * c.delta:g}); cost range of a return: {lo:g} .. {hi:g}; 2 CPU cores.")
    text = table(certs, head)
    print(text)
    if a.out:
        os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
        with open(a.out, "w") as f:
            f.write(text + "\n")
        with open(os.path.splitext(a.out)[0] + ".json", "w") as f:
            json.dump(certs, f, indent=1)


if __name__ == "__main__":
    main()
