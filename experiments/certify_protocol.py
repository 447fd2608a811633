"""The held-out certificate on the CartPole-Goal s = 0.1 protocol (issue: guarantees).

Trains PB-LRL (defaults, N = 50) for S seeds x T tasks, then for every seed draws M fresh
held-out tasks and compares their zero-shot cost with the last window's bounds. Prints a
markdown table and writes it (and the JSON) to --out.

    python experiments/certify_protocol.py --seeds 10 --tasks 2000 --heldout 1000 \
        --out docs/results_certificates.md
"""

from __future__ import annotations

import argparse
import json
import os
import time

from pblrl_jax import experiment
from pblrl_jax.certify import certify
from pblrl_jax.config import Config
from pblrl_jax.loop import make_train


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--tasks", type=int, default=2000)
    ap.add_argument("--heldout", type=int, default=1000)
    ap.add_argument("--N", type=int, default=50)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    c = Config(env="cartpole-goal", env_kwargs={"s": 0.1}, N=a.N)
    tr = make_train(c)
    t0 = time.perf_counter()
    res = experiment.run(c, n_seeds=a.seeds, n_tasks=a.tasks, chunk_size=500, trainer=tr)
    t1 = time.perf_counter()
    certs = certify(tr, res.state, n_tasks=a.heldout)
    t2 = time.perf_counter()
    lines = [
        f"CartPole-Goal s = 0.1, N = {a.N}, {a.seeds} seeds x {a.tasks} tasks (train "
        f"{t1 - t0:.0f} s), M = {a.heldout} held-out tasks per seed (certify {t2 - t1:.0f} s), "
        f"delta = {c.delta}. Costs are normalised to [0, 1].",
        "",
        "| seed | window cost | KL(P‖P0) | eq. 5 bound | kl-inv bound | kl-inv + MC | held-out cost | held-out test bound | held-out < kl-inv |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for x in certs:
        lines.append(
            f"| {x['seed']} | {x['window_cost']:.4f} | {x['kl']:.3f} | {x['bound_sqrt']:.4f} | "
            f"{x['bound_klinv']:.4f} | {x['bound_klinv_mc']:.4f} | {x['heldout_cost']:.4f} | "
            f"{x['heldout_test_bound']:.4f} | {'yes' if x['heldout_below_bound_klinv'] else 'NO'} |")
    text = "\n".join(lines)
    print(text)
    if a.out:
        os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
        with open(a.out, "w") as f:
            f.write(text + "\n")
        with open(os.path.splitext(a.out)[0] + ".json", "w") as f:
            json.dump(certs, f, indent=1)


if __name__ == "__main__":
    main()
