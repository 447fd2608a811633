"""What `pblrl certify RUN` (its defaults) costs against the run it certifies, per family.

    python benchmarks/certify_ratio.py [--families F ...] [--repeat R] [--root DIR] [--reuse]
                                       [--python CMD ...]

For each family: `pblrl run` of a small PB-LRL run (`FAMILIES`: 4 seeds, the family's
experiment file, `--no-plot`) into ROOT/<family>, then `pblrl certify ROOT/<family>`; each as a
whole process, R times (median; the first of each also warms the persistent compilation cache,
as any second call of a command does). Prints the run's and certify's wall seconds, certify's
own split (`part_seconds` of certificate.json: `heldout` P_k's and P_{k+1}'s M = 1000 held-out
tasks, `posterior` the re-created window, `span` the span certificates; compile included;
`other` = the rest of the process: imports, the checkpoint's restore, the bounds' arithmetic)
and the ratio certify / run. `--reuse` keeps run directories that exist (timing certify only;
the run's wall time is then read from its summary.json, compile included, without the
process's start). `--python` runs the commands with another interpreter line (e.g.
`env PYTHONPATH=/path/to/old/checkout python` to time another checkout's code).
docs/RUNNER.md ("certify", "What it costs") has the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

# family -> (experiment file, tasks, extra --set values)
FAMILIES = {
    "cartpole-goal": ("experiments/default.yaml", 200, []),
    "cartpole-mass": ("experiments/fig3a.yaml", 200, ["method=pblrl"]),
    "lunarlander-goal": ("experiments/fig4.yaml", 200, ["method=pblrl"]),
    "swimmer-vel": ("experiments/fig5.yaml", 50, ["method=pblrl"]),
    "halfcheetah-vel": ("experiments/halfcheetah_vel.yaml", 50, ["method=pblrl"]),
}
SEEDS = 4
PARTS = ("heldout", "posterior", "span")


def timed(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--families", nargs="+", default=list(FAMILIES), choices=list(FAMILIES))
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--root", default="runs/certify_ratio")
    p.add_argument("--reuse", action="store_true")
    p.add_argument("--python", nargs="+", default=[sys.executable])
    a = p.parse_args(argv)
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    py = a.python + ["-m", "pblrl_jax.cli"]
    print(f"{'family':17} {'run s':>7} {'certify s':>9} {'heldout':>8} {'posterior':>9} "
          f"{'span':>7} {'other':>7} {'ratio':>6}")
    for fam in a.families:
        path, tasks, sets = FAMILIES[fam]
        out = os.path.join(a.root, fam)
        run = py + ["run", os.path.join(here, path), "--seeds", str(SEEDS), "--tasks", str(tasks),
                    "--out", out, "--overwrite", "--no-plot", "--quiet"]
        run += ["--set", *sets] if sets else []
        if a.reuse and os.path.isdir(out):
            with open(os.path.join(out, "summary.json")) as f:
                run_s = json.load(f)["wall_s"]
        else:
            run_s = statistics.median(timed(run) for _ in range(a.repeat))
        cert, parts = [], []
        for _ in range(a.repeat):
            cert.append(timed(py + ["certify", out]))
            with open(os.path.join(out, "certificate.json")) as f:
                c = json.load(f)
            parts.append((c["part_seconds"], c["seconds"]))
        cert_s = statistics.median(cert)
        split = {k: statistics.median(pp.get(k, 0.0) for pp, _ in parts) for k in PARTS}
        other = cert_s - sum(split.values())
        print(f"{fam:17} {run_s:7.1f} {cert_s:9.1f} {split['heldout']:8.1f} "
              f"{split['posterior']:9.1f} {split['span']:7.1f} {other:7.1f} "
              f"{cert_s / run_s:6.2f}", flush=True)


if __name__ == "__main__":
    main()
