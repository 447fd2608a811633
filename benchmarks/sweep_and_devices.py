"""Wall time of a sweep as one call against its grid points run one after another, and of
2 forced host devices against 1.

Prints JSON lines. Each measurement runs in its own subprocess (the device count is fixed when
JAX starts: XLA_FLAGS=--xla_force_host_platform_device_count=D).

    python benchmarks/sweep_and_devices.py                      # Fig 6a grid N = 25, 50, 100
    python benchmarks/sweep_and_devices.py --seeds 10 --tasks 2000   # the full protocol
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def _child(mode: str, seeds: int, tasks: int, ns: list[int]) -> dict:
    import jax

    from pblrl_jax.runs import experiment
    from pblrl_jax.core.config import Config
    from pblrl_jax.core.loop import make_train
    from pblrl_jax.runs.sweep import run_sweep

    c = Config(env="cartpole-goal", env_kwargs={"s": 0.1})
    t0 = time.perf_counter()
    if mode == "sweep":
        res = run_sweep(c, {"N": ns}, n_seeds=seeds, n_tasks=tasks)
        compile_s = res.compile_s
    elif mode == "sequential":
        tr = make_train(c)  # N is traced: the grid points share one compiled program
        compile_s = 0.0
        for n in ns:
            r = experiment.run(c.replace(N=n), n_seeds=seeds, n_tasks=tasks, trainer=tr)
            compile_s += r.compile_s
    else:  # "seeds": a plain run, to compare device counts
        r = experiment.run(c, n_seeds=seeds, n_tasks=tasks)
        compile_s = r.compile_s
    wall = time.perf_counter() - t0
    return {"bench": mode, "devices": jax.device_count(), "grid_N": ns if mode != "seeds" else None,
            "seeds": seeds, "tasks": tasks, "wall_s": round(wall, 2),
            "compile_s": round(compile_s, 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--tasks", type=int, default=200)
    ap.add_argument("--N", type=int, nargs="+", default=[25, 50, 100])
    ap.add_argument("--_child", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a._child:
        print(json.dumps(_child(a._child[0], a.seeds, a.tasks, a.N)), flush=True)
        return
    runs = [("sweep", 1), ("sequential", 1), ("seeds", 1), ("seeds", 2)]
    for mode, dev in runs:
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={dev}",
                   JAX_PLATFORMS="cpu")
        cmd = [sys.executable, __file__, "--_child", mode, str(dev), "--seeds", str(a.seeds),
               "--tasks", str(a.tasks), "--N", *map(str, a.N)]
        subprocess.run(cmd, env=env, check=True)


if __name__ == "__main__":
    main()
