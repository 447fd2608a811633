"""Fault figures of `pblrl run --distributed` with 3 local CPU processes (127.0.0.1, gloo), each
printed as it is measured:

1. the reference: one uninterrupted 3-process run of the tiny CartPole-Goal config (7 seeds x
   16 tasks, padded to 3 lanes a process), with `ss -ltn` of the coordinator's ports taken
   while it runs;
2. `--tries` kills: 3 processes (process 0 sleeping DELAY s after each metrics chunk, so the
   run lasts long enough to be hit anywhere), kill -9 of a random process at a random moment
   between the run's start (progress.json written: every process joined) and 90% of the
   reference's run time; for each survivor the seconds from the kill to its exit, its exit
   status and its stderr lines (whole in OUT/try<i>-kill-p<j>.err); then `pblrl resume DIR
   --distributed` on 3 processes (OUT/try<i>-resume-p<j>.err) and the metrics compared with
   the reference bit for bit;
3. bad launches: process counts that disagree, an id given twice, another --out on one
   process, a coordinator port in use, no process 0; each process's exit status, seconds from
   its start and its stderr, and whether anything was written.

    python benchmarks/distributed_faults.py --out /tmp/faults                # all, 10 tries
    python benchmarks/distributed_faults.py --out /tmp/faults --tries 2 --skip-launches

Run from the repository root with the package installed (`pip install -e .`). Each try costs
two 3-process runs (about 1.5 to 4 min on a loaded 2-core machine).
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import socket
import subprocess
import sys
import time

import numpy as np
import yaml

CONFIG = {"env": "cartpole-goal", "env_kwargs": {"s": 0.1}, "method": "pblrl", "N": 2,
          "seeds": 7, "tasks": 16, "chunk": 2, "checkpoint_every": 4, "horizon": 20,
          "episodes": {"cost": 2, "finetune": 2, "per_update": 2}}
SLOW_CLI = """
import sys, time
import pblrl_jax.runs.metrics_store as r
_write = r.write_chunk
def slow(*a):
    out = _write(*a)
    time.sleep(float(sys.argv[1]))
    return out
r.write_chunk = slow
from pblrl_jax.cli import main
sys.exit(main(sys.argv[2:]))
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(out_dir: str, args: list, n: int = 3, delay=None, tails=None) -> list:
    port = free_port()
    prefix = [sys.executable, "-m", "pblrl_jax.cli"]
    if delay is not None:
        script = os.path.join(out_dir, "slow_cli.py")
        with open(script, "w") as f:
            f.write(SLOW_CLI)
        prefix = [sys.executable, script, str(delay)]
    tails = tails or [["--num-processes", str(n), "--process-id", str(i)] for i in range(n)]
    procs = []
    for tail in tails:
        p = subprocess.Popen(prefix + args + ["--distributed", "--coordinator",
                                              f"127.0.0.1:{port}", "--quiet", *tail],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             cwd=out_dir)
        p.t0, p.port = time.time(), port
        procs.append(p)
    return procs


def metrics(run: str) -> dict:
    from pblrl_jax.runs import metrics_store

    return metrics_store.load_metrics(run)[0]


def reference(out: str, cfg: str) -> tuple[str, float]:
    ref = os.path.join(out, "reference")
    shutil.rmtree(ref, ignore_errors=True)
    procs = launch(out, ["run", cfg, "--out", ref, "--no-plot"])
    t_start, seen = None, set()
    while procs[0].poll() is None:
        if t_start is None and os.path.exists(os.path.join(ref, "progress.json")):
            t_start = time.time()
        ss = subprocess.run(["ss", "-ltn"], capture_output=True, text=True).stdout
        seen |= {line.split()[3] for line in ss.splitlines()[1:]
                 if line.split()[3].endswith(f":{procs[0].port}") or "127.0.0.1" in line}
        time.sleep(0.5)
    outs = [p.communicate() for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    run_s = time.time() - (t_start or procs[0].t0)
    print(f"reference: 3 processes, {run_s:.1f} s from the start of the run to its end; "
          f"ss -ltn while it ran, coordinator port {procs[0].port}: "
          f"{sorted(x for x in seen if x.endswith(f':{procs[0].port}'))}; every listening "
          f"socket on a loopback address then: {sorted(seen)}", flush=True)
    return ref, run_s


def one_try(out: str, cfg: str, ref: str, run_s: float, i: int, delay: float) -> dict:
    run = os.path.join(out, f"try{i}")
    shutil.rmtree(run, ignore_errors=True)
    victim = random.randrange(3)
    procs = launch(out, ["run", cfg, "--out", run, "--no-plot"], delay=delay)
    while not os.path.exists(os.path.join(run, "progress.json")):
        assert procs[0].poll() is None, procs[0].communicate()
        time.sleep(0.05)
    wait = random.uniform(0, 0.9 * run_s)
    time.sleep(wait)
    procs[victim].kill()
    t_kill = time.time()
    exits = {}
    while len(exits) < 2:
        for j, p in enumerate(procs):
            if j != victim and j not in exits and p.poll() is not None:
                exits[j] = time.time() - t_kill
        time.sleep(0.02)
    outs = [p.communicate() for p in procs]
    _keep(out, f"try{i}-kill", outs)
    lines = {j: [x for x in outs[j][1].splitlines() if x.strip()] for j in exits}
    res = {"try": i, "victim": victim, "at_s": round(wait, 1),
           "exit_s": {j: round(t, 2) for j, t in exits.items()},
           "rc": {j: procs[j].returncode for j in exits},
           "lines": {j: len(v) for j, v in lines.items()},
           "said": {j: (v[0][:150] if v else "") for j, v in lines.items()}}
    procs = launch(out, ["resume", run, "--no-plot"])
    routs = [p.communicate() for p in procs]
    _keep(out, f"try{i}-resume", routs)
    if all(p.returncode == 0 for p in procs):
        a, b = metrics(run), metrics(ref)
        res["resume_bit_identical"] = sorted(a) == sorted(b) and all(
            np.array_equal(a[k], b[k], equal_nan=True) for k in a)
    else:
        res["resume_bit_identical"] = f"resume failed: {[o[1][-300:] for o in routs]}"
    print(res, flush=True)
    return res


def _keep(out: str, name: str, outs: list) -> None:
    """Each process's stderr, whole, as OUT/NAME-p<i>.err."""
    for j, (_, err) in enumerate(outs):
        with open(os.path.join(out, f"{name}-p{j}.err"), "w") as f:
            f.write(err)


def bad_launches(out: str, cfg: str, timeout: int) -> None:
    t = ["--init-timeout", str(timeout)]
    cases = {
        "counts disagree (3 and 2)": [["--num-processes", "3", "--process-id", "0", *t],
                                      ["--num-processes", "2", "--process-id", "1", *t]],
        "id 1 twice": [["--num-processes", "3", "--process-id", str(i), *t] for i in (0, 1, 1)],
        "another --out on process 1": [["--num-processes", "2", "--process-id", "0", *t],
                                       ["--num-processes", "2", "--process-id", "1", *t,
                                        "--out", "other"]],
        "no process 0": [["--num-processes", "2", "--process-id", "1", *t]],
    }
    for name, tails in cases.items():
        shutil.rmtree(os.path.join(out, "bad"), ignore_errors=True)
        procs = launch(out, ["run", cfg, "--out", "bad", "--no-plot"], tails=tails)
        _report(name, procs, out)
    with socket.socket() as s:  # the coordinator's port held by another program
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        procs = [subprocess.Popen([sys.executable, "-m", "pblrl_jax.cli", "run", cfg, "--out",
                                   "bad", "--no-plot", "--distributed", "--coordinator",
                                   f"127.0.0.1:{port}", "--quiet", "--num-processes", "2",
                                   "--process-id", str(i), *t],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                  cwd=out) for i in (0, 1)]
        for p in procs:
            p.t0 = time.time()
        _report("coordinator port in use", procs, out)


def _report(name: str, procs: list, out: str) -> None:
    rows = []
    for p in procs:
        _, err = p.communicate(timeout=600)
        rows.append((p.returncode, round(time.time() - p.t0, 1), err.strip()))
    wrote = os.path.exists(os.path.join(out, "bad")) or os.path.exists(os.path.join(out, "other"))
    print(f"bad launch [{name}]: written: {wrote}", flush=True)
    for i, (rc, s, err) in enumerate(rows):
        print(f"  process {i}: exit {rc} after {s} s, {len(err.splitlines())} line(s): {err}",
              flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="scratch folder for the runs")
    ap.add_argument("--tries", type=int, default=10)
    ap.add_argument("--delay", type=float, default=0.5, help="process 0's sleep per chunk")
    ap.add_argument("--init-timeout", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-launches", action="store_true")
    a = ap.parse_args()
    random.seed(a.seed)
    out = os.path.abspath(a.out)
    os.makedirs(out, exist_ok=True)
    cfg = os.path.join(out, "tiny7.yaml")
    with open(cfg, "w") as f:
        yaml.safe_dump(CONFIG, f)
    if not a.skip_launches:
        bad_launches(out, cfg, a.init_timeout)
    if a.tries:
        ref, run_s = reference(out, cfg)
        results = [one_try(out, cfg, ref, run_s, i, a.delay) for i in range(a.tries)]
        exits = [t for r in results for t in r["exit_s"].values()]
        ok = [r for r in results if r["resume_bit_identical"] is True
              and all(v == 1 for v in r["lines"].values())
              and all(c == 4 for c in r["rc"].values())]
        print(f"{len(results)} kills: survivors out after {min(exits):.2f} to {max(exits):.2f} s "
              f"(median {np.median(exits):.2f}); {len(ok)} of {len(results)} with one pblrl line "
              "per survivor, exit 4 and a bit-identical resume", flush=True)


if __name__ == "__main__":
    main()
