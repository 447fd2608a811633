"""The lifelong loop: `lax.scan` over tasks, `vmap` over seeds, one `jit` per configuration.

`make_train(config)` returns a `Trainer`:
  - `init(seed_ids: i32[S]) -> LoopState` (leading axis S), seed i's stream depends only on
    (config.seed, i), so a seed gives the same result whatever S it is run with;
  - `run_chunk(state, hyper, n_tasks) -> (state, metrics)`, jitted, vmapped over seeds, with
    `hyper` traced and `n_tasks` static. Metrics have shape [S, n_tasks, ...].
  - `run_chunk_grid(state, hyper, n_tasks)`: the same over a grid of G hyper-parameter points
    (state [G, S], hyper leaves [G]; metrics [G, S, n_tasks, ...]), one compiled call.
Task t's randomness is `fold_in(seed key, t)`, and the whole per-task computation sits inside
the scan body, so T tasks in chunks of K give bit-identical metrics to one chunk of T.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
from flax import struct

import envs
from pblrl_jax import methods
from pblrl_jax.config import Config, Hyper
from pblrl_jax.methods.common import MethodContext
from pblrl_jax.policy import make_policy


@struct.dataclass
class LoopState:
    """Per-seed loop state. `key` is raw uint32[2] key data (checkpoint-friendly)."""

    key: jax.Array
    task_index: jax.Array  # i32[]
    method: object


@dataclasses.dataclass(frozen=True, eq=False)
class Trainer:
    config: Config
    family: envs.TaskFamily
    context: MethodContext
    init: Callable
    run_chunk: Callable
    run_chunk_grid: Callable
    task: Callable  # the un-jitted, un-vmapped single-seed task step (for tests and tools)


def make_train(config: Config) -> Trainer:
    family = envs.make(config.env, max_steps=config.horizon, **config.env_kwargs_dict)
    policy = make_policy(family.obs_dim, family.action_kind, family.action_dim, config.hidden)
    ctx = MethodContext(config=config, family=family, policy=policy)
    method = methods.make(ctx)

    def init_one(seed_id: jax.Array) -> LoopState:
        key = jax.random.fold_in(jax.random.PRNGKey(config.seed), seed_id)
        k_loop, k_method = jax.random.split(key)
        return LoopState(key=k_loop, task_index=jnp.int32(0), method=method.init(k_method))

    def task(state: LoopState, hyper: Hyper):
        k = jax.random.fold_in(state.key, state.task_index)
        k_task, k_step = jax.random.split(k)
        env_params = family.sample_params(k_task)
        mstate, metrics = method.task_step(state.method, k_step, env_params, state.task_index, hyper)
        metrics = dict(metrics, task_param=family.task_param(env_params))
        return state.replace(task_index=state.task_index + 1, method=mstate), metrics

    def run_one(state: LoopState, hyper: Hyper, n_tasks: int):
        return jax.lax.scan(lambda s, _: task(s, hyper), state, None, length=n_tasks)

    per_seed = jax.vmap(run_one, in_axes=(0, None, None))
    run_chunk = jax.jit(per_seed, static_argnums=2)
    # A grid of hyper-parameters times the seeds: states [G, S], hyper leaves [G].
    run_chunk_grid = jax.jit(jax.vmap(per_seed, in_axes=(0, 0, None)), static_argnums=2)
    init = jax.jit(jax.vmap(init_one))
    return Trainer(config=config, family=family, context=ctx, init=init, run_chunk=run_chunk,
                   run_chunk_grid=run_chunk_grid, task=task)
