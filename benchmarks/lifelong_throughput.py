"""Throughput of the lifelong loop, and of our CartPole stepping against gymnax's.

Prints one JSON line per measurement:
  {"bench": "loop", "seeds": S, "tasks": T, "compile_s": ..., "run_s": ..., "tasks_per_s": ...,
   "env_steps_per_s_taken": ..., "env_steps_per_s_budget": ..., "peak_rss_mib": ...}
  {"bench": "env_step", "env": "ours-cartpole-goal" | "gymnax-CartPole-v1", "batch": 1024, ...}

Each loop configuration runs in its own subprocess so that its peak memory (max RSS) is its own.
tasks/s counts tasks of one seed per second of wall time (S seeds run together), the paper
protocol's unit; env steps/s counts all seeds.

    python benchmarks/lifelong_throughput.py                 # 1, 10, 100 seeds, 200 tasks
    python benchmarks/lifelong_throughput.py --seeds 10 --tasks 2000   # the paper protocol
    python benchmarks/lifelong_throughput.py --seeds 10 --tasks 2000 --skip-env --seed-groups 2 \
        --set kernels=reference                 # with the kernels of runs before `kernels`
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time


def bench_loop(seeds: int, tasks: int, chunk: int, env: str, seed_groups: int = 1,
               config: str = "") -> dict:
    import jax
    import numpy as np

    from pblrl_jax.runs import experiment
    from pblrl_jax.core.config import Config

    from pblrl_jax.runs.experiment_file import parse_value

    sets = dict(kv.split("=", 1) for kv in config.split(",") if kv)
    c = Config.create(env=env, **{k: parse_value(v) for k, v in sets.items()})
    t0, r0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF)
    res = experiment.run(c, n_seeds=seeds, n_tasks=tasks, chunk_size=min(chunk, tasks),
                         seed_groups=seed_groups)
    r1, wall = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter() - t0
    cpu = (r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime) / wall
    s = experiment.summarize(res)
    ret = experiment.task_returns(res.metrics)
    w = min(200, tasks)
    return {
        "bench": "loop", "env": env, "seeds": seeds, "tasks": tasks, "chunk": chunk,
        "seed_groups": seed_groups, "config": {k: parse_value(v) for k, v in sets.items()},
        "wall_s": round(wall, 2), "cpu_percent": round(100 * cpu),
        f"return_first_{w}": round(float(ret[:, :w].mean()), 2),
        f"return_last_{w}": round(float(ret[:, -w:].mean()), 2),
        "compile_s": round(s["compile_s"], 2), "run_s": round(s["run_s"], 2),
        "tasks_per_s": round(s["tasks_per_s"], 2),
        "env_steps_per_s_taken": round(s["env_steps_per_s_taken"]),
        "env_steps_per_s_budget": round(s["env_steps_per_s_budget"]),
        "env_steps_taken": s["env_steps_taken"], "env_steps_budget": s["env_steps_budget"],
        "mean_return": round(float(ret.mean()), 2),
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "backend": jax.default_backend(),
    }


def bench_env(batch: int, steps: int) -> list[dict]:
    import jax
    import jax.numpy as jnp
    from gymnax.environments.classic_control.cartpole import CartPole

    import envs

    out = []
    fam = envs.make("cartpole-goal")
    for name, env, params in (
        ("ours-cartpole-goal", fam.env, fam.sample_params(jax.random.PRNGKey(0))),
        ("gymnax-CartPole-v1", CartPole(), CartPole().default_params),
    ):
        # The same scan for both: trivial alternating policy, gymnax's auto-resetting `step`.
        def run(key):
            keys = jax.random.split(key, batch)
            obs, state = jax.vmap(env.reset, in_axes=(0, None))(keys, params)

            def body(carry, t):
                state, acc = carry
                a = jnp.full((batch,), t % 2, jnp.int32)
                # Fresh keys every step, so auto-reset's draw cannot be hoisted out of the loop.
                k = jax.vmap(jax.random.fold_in, in_axes=(0, None))(keys, t)
                _, state, r, _, _, _ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                    k, state, a, params)
                return (state, acc + r.sum()), None

            (state, acc), _ = jax.lax.scan(body, (state, 0.0), jnp.arange(steps))
            return acc

        f = jax.jit(run)
        t0 = time.perf_counter()
        f(jax.random.PRNGKey(0)).block_until_ready()
        compile_s = time.perf_counter() - t0
        reps = 5
        t0 = time.perf_counter()
        for i in range(reps):
            f(jax.random.PRNGKey(i + 1)).block_until_ready()
        dt = (time.perf_counter() - t0) / reps
        out.append({"bench": "env_step", "env": name, "batch": batch, "steps": steps,
                    "compile_s": round(compile_s, 2), "steps_per_s": round(batch * steps / dt)})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 10, 100])
    ap.add_argument("--tasks", type=int, default=200)
    ap.add_argument("--chunk", type=int, default=200)
    ap.add_argument("--env", default="cartpole-goal")
    ap.add_argument("--env-batch", type=int, default=1024)
    ap.add_argument("--env-steps", type=int, default=300)
    ap.add_argument("--skip-env", action="store_true")
    ap.add_argument("--seed-groups", type=int, default=1,
                    help="seed groups run side by side from threads (driver.run_chunks)")
    ap.add_argument("--set", default="", metavar="K=V,K=V",
                    help="Config fields, e.g. kernels=reference,parallel_tasks=5")
    ap.add_argument("--_one", type=int, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a._one is not None:
        print(json.dumps(bench_loop(a._one, a.tasks, a.chunk, a.env, a.seed_groups, a.set)),
              flush=True)
        return
    for s in a.seeds:
        cmd = [sys.executable, __file__, "--_one", str(s), "--tasks", str(a.tasks),
               "--chunk", str(a.chunk), "--env", a.env,
               "--seed-groups", str(a.seed_groups if s % a.seed_groups == 0 else 1),
               "--set", a.set]
        subprocess.run(cmd, check=True)
    if not a.skip_env:
        for line in bench_env(a.env_batch, a.env_steps):
            print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main()
