"""Swimmer-Vel throughput: raw MJX stepping, the env's step, the loop's rollout, gymnasium.

Prints one JSON line per measurement (steps are env steps of dt = 0.04 s, 4 physics substeps):
  {"bench": "raw_mjx" | "env_step" | "rollout", "integrator": ..., "batch": B, "horizon": H,
   "compile_s": ..., "steps_per_s": ...}
  {"bench": "overhead", "integrator": ..., "batch": B, "rollout_over_raw": ..., "env_over_raw": ...}
  {"bench": "gymnasium", "env": "Swimmer-v5", "batch": 1, "steps_per_s": ...}

- raw_mjx: `mjx.step` in a `lax.scan` of 4 * H substeps on a full `mjx.Data`, vmapped over B.
- env_step: `env.step_env` in a `lax.scan` of H steps, vmapped over B (B tasks).
- rollout: `pblrl_jax.rollout.rollout` with B episodes of the Gaussian policy of
  `make_policy(8, "continuous", 2)`, horizon H (policy forward, noise, masks, buffers included).
steps/s counts all B environments; the time is the best of `--repeats` runs after compiling.

    python benchmarks/swimmer_throughput.py                       # rk4 and euler, B = 1, 10, 64
    python benchmarks/swimmer_throughput.py --integrators rk4 --batches 1 --horizon 50
"""

from __future__ import annotations

import argparse
import json
import time


def _time(fn, *args, repeats: int):
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return compile_s, best


def bench(integrator: str, batch: int, horizon: int, repeats: int) -> list[dict]:
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    import envs
    from envs import swimmer
    from pblrl_jax.policy import make_policy
    from pblrl_jax.rollout import rollout

    fam = envs.make("swimmer-vel", max_steps=horizon, integrator=integrator)
    env = fam.env
    key = jax.random.PRNGKey(0)
    params = jax.vmap(fam.sample_params)(jax.random.split(key, batch))
    _, state0 = jax.vmap(env.reset_env)(jax.random.split(key, batch), params)
    actions = jax.random.uniform(key, (horizon, batch, 2), jnp.float32, -1.0, 1.0)
    out = []
    base = {"integrator": integrator, "batch": batch, "horizon": horizon}

    # Raw MJX: full mjx.Data carried through 4 * H substeps.
    m = env.mjx_model

    @jax.jit
    def raw(state0, actions):
        d = jax.vmap(lambda q, v: mjx.make_data(m).replace(qpos=q, qvel=v))(
            state0.qpos, state0.qvel
        )
        ctrl = jnp.repeat(actions, swimmer.FRAME_SKIP, axis=0)

        def sub(d, u):
            return jax.vmap(mjx.step, in_axes=(None, 0))(m, d.replace(ctrl=u)), None

        d, _ = jax.lax.scan(sub, d, ctrl)
        return d.qpos

    c, t = _time(raw, state0, actions, repeats=repeats)
    res = {"raw_mjx": t}
    out.append({"bench": "raw_mjx", **base, "compile_s": round(c, 2),
                "steps_per_s": round(batch * horizon / t, 1)})

    @jax.jit
    def env_scan(state0, actions, params):
        step = jax.vmap(env.step_env, in_axes=(None, 0, 0, 0))

        def f(s, a):
            _, s, r, _, _ = step(key, s, a, params)
            return s, r

        return jax.lax.scan(f, state0, actions)[1].sum()

    c, t = _time(env_scan, state0, actions, params, repeats=repeats)
    res["env_step"] = t
    out.append({"bench": "env_step", **base, "compile_s": round(c, 2),
                "steps_per_s": round(batch * horizon / t, 1)})

    pol = make_policy(8, "continuous", 2)
    theta = pol.init_theta(key)
    p1 = fam.sample_params(key)

    @jax.jit
    def roll(k, theta):
        traj = rollout(k, theta, env, p1, pol, batch, horizon, stochastic_step=fam.stochastic_step)
        return traj.returns

    c, t = _time(roll, key, theta, repeats=repeats)
    res["rollout"] = t
    out.append({"bench": "rollout", **base, "compile_s": round(c, 2),
                "steps_per_s": round(batch * horizon / t, 1)})
    out.append({"bench": "overhead", **base,
                "rollout_over_raw": round(res["rollout"] / res["raw_mjx"], 3),
                "env_over_raw": round(res["env_step"] / res["raw_mjx"], 3)})
    return out


def bench_gymnasium(steps: int) -> dict:
    import gymnasium as gym
    import numpy as np

    g = gym.make("Swimmer-v5").unwrapped
    g.reset(seed=0)
    acts = np.random.default_rng(0).uniform(-1, 1, (steps, 2))
    t0 = time.perf_counter()
    for a in acts:
        g.step(a)
    t = time.perf_counter() - t0
    return {"bench": "gymnasium", "env": "Swimmer-v5", "integrator": "rk4", "batch": 1,
            "steps_per_s": round(steps / t, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--integrators", nargs="+", default=["rk4", "euler"])
    ap.add_argument("--batches", nargs="+", type=int, default=[1, 10, 64])
    ap.add_argument("--horizon", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--gym-steps", type=int, default=3000)
    a = ap.parse_args()
    import jax

    print(json.dumps(bench_gymnasium(a.gym_steps)), flush=True)
    for integ in a.integrators:
        for b in a.batches:
            for line in bench(integ, b, a.horizon, a.repeats):
                line["backend"] = jax.default_backend()
                print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main()
