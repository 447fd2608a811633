"""Swimmer-Vel throughput: raw stepping, the env's step, the loop's rollout, gymnasium.

Prints one JSON line per measurement (steps are env steps of dt = 0.04 s, 4 physics substeps):
  {"bench": "raw_mjx" | "raw_mujoco" | "env_step" | "rollout", "integrator": ...,
   "env_backend": "mjx" | "mujoco", "batch": B, "horizon": H, "compile_s": ..., "steps_per_s": ...}
  {"bench": "overhead", "integrator": ..., "batch": B, "rollout_over_raw": ..., "env_over_raw": ...}
  {"bench": "gymnasium", "env": "Swimmer-v5", "batch": 1, "steps_per_s": ...}
("backend" is JAX's device backend, "env_backend" the env's physics backend, --backends.)

- raw_mjx (env backend "mjx"): `mjx.step` in a `lax.scan` of 4 * H substeps on a full
  `mjx.Data`, vmapped over B.
- raw_mujoco (env backend "mujoco"): the C backend's host stepper (`env.stepper`, one
  `mujoco.rollout` call of B states x 4 substeps) called H times from Python, no JAX.
- env_step: `env.step_env` in a `lax.scan` of H steps, vmapped over B (B tasks).
- rollout: `pblrl_jax.core.rollout.rollout` with B episodes of the Gaussian policy of
  `make_policy(8, "continuous", 2)`, horizon H (policy forward, noise, buffers included), as the
  loop calls it (`never_terminates=True` for Swimmer-Vel: one plain scan).
- rollout_masked (with --masked): the same with `never_terminates=False`, the masked
  while_loop over blocks that terminating envs use.
- --loop: instead, the lifelong loop (PB-LRL defaults, horizon --horizon, 10 + 10 episodes per
  task, --seeds seeds vmapped, --tasks tasks in chunks of --chunk, --seed-groups groups of seeds
  from threads, --parallel-tasks tasks of a window vmapped): s per task, projected 1000-task time
  (1000 x s/task + compile); with the C backend also the seconds spent in the host physics
  calls per task (summed over threads) and per call, the rest being the policy, gradients and
  fine-tuning updates.
steps/s counts all B environments; the time is the best of `--repeats` runs after compiling
all of them, the functions timed in turns (round robin) so that load changes hit all alike.

    python benchmarks/swimmer_throughput.py                       # rk4 and euler, B = 1, 10, 64
    python benchmarks/swimmer_throughput.py --integrators rk4 --batches 1 --horizon 50
    python benchmarks/swimmer_throughput.py --horizon 50 --batches 10 64 --masked
    python benchmarks/swimmer_throughput.py --loop --horizon 300 --seeds 10 --tasks 6 --chunk 2
    python benchmarks/swimmer_throughput.py --integrators rk4 --batches 100 --backends mujoco
    python benchmarks/swimmer_throughput.py --loop --horizon 300 --seeds 10 --tasks 4 --chunk 2 \
        --integrators rk4 --backends mjx mujoco
    python benchmarks/swimmer_throughput.py --loop --horizon 300 --seeds 10 --tasks 50 --chunk 25 \
        --integrators rk4 --backends mujoco --parallel-tasks 25 --seed-groups auto   # fig5.yaml's
"""

from __future__ import annotations

import argparse
import json
import time


def _compile(fn, *args) -> float:
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0


def _time_round_robin(fns: dict, repeats: int) -> dict:
    """Best of `repeats` runs of each (fn, args), taken in turns so load drifts hit all alike."""
    import jax

    best = {name: float("inf") for name in fns}
    for _ in range(repeats):
        for name, (fn, args) in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            best[name] = min(best[name], time.perf_counter() - t0)
    return best


def bench(integrator: str, batch: int, horizon: int, repeats: int,
          masked: bool = False, backend: str = "mjx") -> list[dict]:
    import jax
    import jax.numpy as jnp
    import numpy as np
    from mujoco import mjx

    import envs
    from envs import swimmer
    from pblrl_jax.core.policy import make_policy
    from pblrl_jax.core.rollout import rollout

    fam = envs.make("swimmer-vel", max_steps=horizon, integrator=integrator, backend=backend)
    env = fam.env
    key = jax.random.PRNGKey(0)
    params = jax.vmap(fam.sample_params)(jax.random.split(key, batch))
    _, state0 = jax.vmap(env.reset_env)(jax.random.split(key, batch), params)
    actions = jax.random.uniform(key, (horizon, batch, 2), jnp.float32, -1.0, 1.0)
    base = {"integrator": integrator, "env_backend": backend, "batch": batch, "horizon": horizon}
    fns = {}
    raw_name = "raw_" + backend

    if backend == "mjx":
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

        fns[raw_name] = (raw, (state0, actions))
    else:
        # Raw C: the host stepper on numpy arrays, H calls of B states (what one callback does).
        def raw(qpos, qvel, actions):
            for a in actions:
                qpos, qvel = env.stepper(qpos, qvel, a)
            return qpos

        fns[raw_name] = (raw, tuple(np.asarray(x) for x in
                                    (state0.qpos, state0.qvel, jnp.clip(actions, -1, 1))))

    @jax.jit
    def env_scan(state0, actions, params):
        step = jax.vmap(env.step_env, in_axes=(None, 0, 0, 0))

        def f(s, a):
            _, s, r, _, _ = step(key, s, a, params)
            return s, r

        return jax.lax.scan(f, state0, actions)[1].sum()

    fns["env_step"] = (env_scan, (state0, actions, params))

    pol = make_policy(8, "continuous", 2)
    theta = pol.init_theta(key)
    p1 = fam.sample_params(key)
    variants = {"rollout": fam.never_terminates}
    if masked:
        variants["rollout_masked"] = False
    for name, never in variants.items():
        @jax.jit
        def roll(k, theta, never=never):
            traj = rollout(k, theta, env, p1, pol, batch, horizon,
                           stochastic_step=fam.stochastic_step, never_terminates=never)
            return traj.returns

        fns[name] = (roll, (key, theta))

    compile_s = {name: _compile(fn, *args) for name, (fn, args) in fns.items()}
    res = _time_round_robin(fns, repeats)
    out = []
    for name in fns:
        line = {"bench": name, **base, "compile_s": round(compile_s[name], 2),
                "steps_per_s": round(batch * horizon / res[name], 1)}
        if name in variants:
            line["never_terminates"] = variants[name]
        out.append(line)
    over = {f"{n}_over_raw": round(res[n] / res[raw_name], 3) for n in variants}
    over.update({f"{n}_over_env": round(res[n] / res["env_step"], 3) for n in variants})
    out.append({"bench": "overhead", **base, **over,
                "env_over_raw": round(res["env_step"] / res[raw_name], 3)})
    return out


class _HostClock:
    """Wraps the C backend's stepper: seconds spent inside the host physics calls (summed over
    the threads that call in) and the number of calls, so the loop's time splits into the
    physics and the rest (policy forward, gradients, fine-tuning updates, XLA's own work)."""

    def __init__(self, inner):
        import threading

        self.inner, self.seconds, self.calls = inner, 0.0, 0
        self._lock = threading.Lock()

    def __call__(self, qpos, qvel, ctrl):
        t0 = time.perf_counter()
        out = self.inner(qpos, qvel, ctrl)
        dt = time.perf_counter() - t0
        with self._lock:
            self.seconds += dt
            self.calls += 1
        return out


def bench_loop(integrator: str, seeds: int, tasks: int, chunk: int, horizon: int,
               backend: str = "mjx", seed_groups=1, parallel_tasks: int = 1,
               n: int = 25) -> dict:
    """The lifelong loop (PB-LRL defaults, N = n, 10 + 10 episodes per task) on Swimmer-Vel.
    The first chunk (its compile excluded) is timed with the others: s per task is their sum
    over `tasks`. With the C backend, also the seconds inside the host physics calls."""
    import jax

    import envs
    from pblrl_jax.runs import experiment
    from pblrl_jax.core.config import Config

    c = Config(env="swimmer-vel", env_kwargs={"integrator": integrator, "backend": backend},
               horizon=horizon, N=n, parallel_tasks=parallel_tasks)
    clock = None
    if backend == "mujoco":
        env = envs.make("swimmer-vel", max_steps=horizon, integrator=integrator,
                        backend=backend).env
        env.stepper = clock = _HostClock(env.stepper)
    chunk_s = []
    res = experiment.run(c, n_seeds=seeds, n_tasks=tasks, chunk_size=chunk,
                         on_chunk=lambda done, m, dt: chunk_s.append(round(dt, 2)),
                         seed_groups=seed_groups)
    s = experiment.summarize(res)
    run_s = sum(chunk_s)
    per_task = run_s / tasks
    line = {"bench": "loop", "integrator": integrator, "env_backend": backend, "seeds": seeds,
            "tasks": tasks, "chunk": chunk, "seed_groups": seed_groups,
            "parallel_tasks": parallel_tasks, "N": n, "horizon": horizon,
            "compile_s": round(s["compile_s"], 2),
            "chunk_s": chunk_s, "s_per_task": round(per_task, 2),
            "env_steps_per_s": round(s["env_steps_per_s_taken"]),
            "projected_1000_tasks_h": round((1000 * per_task + s["compile_s"]) / 3600, 2),
            "mean_return": round(float(experiment.task_returns(res.metrics).mean()), 3),
            "backend": jax.default_backend()}
    if clock is not None:
        # Host seconds are summed over calling threads (seed groups overlap them).
        line.update(host_calls=clock.calls, host_call_s_per_task=round(clock.seconds / tasks, 3),
                    host_call_ms=round(1e3 * clock.seconds / max(clock.calls, 1), 3),
                    host_threads=env.stepper.inner.threads)
    return line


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
    ap.add_argument("--backends", nargs="+", default=["mjx"], choices=["mjx", "mujoco"],
                    help="the env's physics backends to measure (env_kwargs.backend)")
    ap.add_argument("--batches", nargs="+", type=int, default=[1, 10, 64])
    ap.add_argument("--horizon", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--gym-steps", type=int, default=3000)
    ap.add_argument("--masked", action="store_true",
                    help="also time the masked while_loop rollout (never_terminates=False)")
    ap.add_argument("--loop", action="store_true",
                    help="time the lifelong loop instead (--seeds, --tasks, --chunk, --horizon)")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--tasks", type=int, default=6)
    ap.add_argument("--chunk", type=int, default=2)
    ap.add_argument("--seed-groups", default="1",
                    help="--loop: seed groups run side by side from threads (driver.run_chunks), "
                         "an integer or auto")
    ap.add_argument("--parallel-tasks", type=int, default=1,
                    help="--loop: tasks of a window vmapped (config parallel_tasks; a divisor "
                         "of --N and of --chunk)")
    ap.add_argument("--N", type=int, default=25, help="--loop: the meta-update period")
    a = ap.parse_args()
    import jax

    if a.loop:
        for integ in a.integrators:
            for backend in a.backends:
                groups = a.seed_groups if a.seed_groups == "auto" else int(a.seed_groups)
                line = bench_loop(integ, a.seeds, a.tasks, a.chunk, a.horizon, backend,
                                  groups, a.parallel_tasks, a.N)
                print(json.dumps(line), flush=True)
        return
    print(json.dumps(bench_gymnasium(a.gym_steps)), flush=True)
    for integ in a.integrators:
        for backend in a.backends:
            for b in a.batches:
                for line in bench(integ, b, a.horizon, a.repeats, a.masked, backend):
                    line["backend"] = jax.default_backend()
                    print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main()
