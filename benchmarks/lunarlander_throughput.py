"""Throughput of the JAX LunarLander port (vmapped lax.scan) and of gymnasium's Box2D env.

Prints one JSON line per measurement: {"impl", "batch", "steps", "steps_per_s", "compile_s"}.
Run: python benchmarks/lunarlander_throughput.py [--batches 1 16 128 1024] [--steps 200]
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs import lunarlander as ll


def bench_port(batch: int, steps: int) -> dict:
    env = ll.LunarLander()
    params = env.default_params

    def run(key):
        keys = jax.random.split(key, batch)
        obs, st = jax.vmap(env.reset_env, in_axes=(0, None))(keys, params)

        def f(c, k):
            obs, st = c
            a = jax.vmap(ll.heuristic)(obs)
            obs, st, r, term, _ = jax.vmap(env.step_env, in_axes=(0, 0, 0, None))(
                jax.random.split(k, batch), st, a, params
            )
            return (obs, st), r

        _, r = jax.lax.scan(f, (obs, st), jax.random.split(key, steps))
        return r.sum()

    fn = jax.jit(run)
    t0 = time.perf_counter()
    fn(jax.random.key(0)).block_until_ready()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    fn(jax.random.key(1)).block_until_ready()
    dt = time.perf_counter() - t0
    return {"impl": "jax-port", "batch": batch, "steps": steps,
            "steps_per_s": batch * steps / dt, "compile_s": compile_s}


def bench_box2d(steps: int) -> dict | None:
    try:
        import importlib.util
        import os

        import gymnasium

        path = os.path.join(os.path.dirname(gymnasium.__file__), "envs", "box2d", "lunar_lander.py")
        spec = importlib.util.spec_from_file_location("_gym_ll", path)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    except Exception:  # Box2D not installed
        return None
    env = mod.LunarLander()
    obs, _ = env.reset(seed=0)
    t0 = time.perf_counter()
    for i in range(steps):
        obs, r, term, trunc, _ = env.step(int(mod.heuristic(env, obs)))
        if term:
            obs, _ = env.reset(seed=i)
    dt = time.perf_counter() - t0
    return {"impl": "gymnasium-box2d", "batch": 1, "steps": steps,
            "steps_per_s": steps / dt, "compile_s": 0.0}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 16, 128, 1024])
    ap.add_argument("--steps", type=int, default=200)
    args = ap.parse_args()
    for b in args.batches:
        print(json.dumps(bench_port(b, args.steps)), flush=True)
    res = bench_box2d(5000)
    if res is not None:
        print(json.dumps(res), flush=True)


if __name__ == "__main__":
    main()
