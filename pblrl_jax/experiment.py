"""Run a whole experiment (S seeds x T tasks) through the jitted loop, and save its metrics.

    from pblrl_jax import devices
from pblrl_jax.config import Config
    from pblrl_jax import experiment
    res = experiment.run(Config(), n_seeds=10, n_tasks=2000)
    experiment.save(res, "runs/demo")

Metrics are numpy arrays with leading axes [S, T] (see `METRIC_DOCS`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from pblrl_jax import devices
from pblrl_jax.config import Config
from pblrl_jax.loop import LoopState, Trainer, make_train

METRIC_DOCS = {
    "cost_returns": "f32[S, T, cost_episodes] return of each zero-shot episode of theta ~ P",
    "finetune_returns": "f32[S, T, finetune_episodes] return of each fine-tuning episode",
    "cost": "f32[S, T] the task's normalised cost in [0, 1] (mean over its cost episodes)",
    "task_param": "f32[S, T] the task parameter (x_goal, or the cart mass)",
    "steps": "i32[S, T] env steps actually taken in the task",
    "is_meta": "bool[S, T] whether a meta update closed the window at this task",
    "window_cost": "f32[S, T] mean cost of the window (NaN where is_meta is False)",
    "kl": "f32[S, T] KL(P||P0) of the window's P and prior (NaN where no meta update)",
    "bound_sqrt": "f32[S, T] eq. 5 bound for the window (NaN where no meta update)",
    "bound_klinv": "f32[S, T] kl-inverse bound for the window (NaN where no meta update)",
}


@dataclasses.dataclass
class Results:
    config: Config
    metrics: dict
    n_seeds: int
    n_tasks: int
    wall_s: float
    compile_s: float
    state: LoopState


def task_returns(metrics: dict) -> np.ndarray:
    """f32[S, T]: the mean return over all of a task's episodes (the training return)."""
    parts = [metrics[k] for k in ("cost_returns", "finetune_returns")
             if k in metrics and metrics[k].shape[-1] > 0]
    return np.concatenate(parts, axis=-1).mean(axis=-1)


def run(
    config: Config,
    n_seeds: int,
    n_tasks: int,
    chunk_size: Optional[int] = None,
    on_chunk: Optional[Callable[[int, dict, float], None]] = None,
    trainer: Optional[Trainer] = None,
    seed_ids: Optional[np.ndarray] = None,
    state: Optional[LoopState] = None,
) -> Results:
    """Runs `n_tasks` tasks for `n_seeds` seeds (vmapped) in chunks of `chunk_size` tasks.

    Args:
      config: the experiment.
      n_seeds: S >= 1 (seed ids 0..S-1 unless `seed_ids` is given).
      n_tasks: T >= 1.
      chunk_size: tasks per jitted call (default T); results do not depend on it.
      on_chunk: called as on_chunk(tasks_done, chunk_metrics, seconds) after each chunk.
      trainer: a `make_train(config)` to reuse (saves its compilation).
      seed_ids: i32[S] seed ids (default 0..S-1); seed i's results do not depend on S.
      state: a `LoopState` (leading axis S) to continue from, e.g. a restored checkpoint; then
        `n_tasks` more tasks are run from `state.task_index`, and the metrics cover only those.
    """
    for name, v in (("n_seeds", n_seeds), ("n_tasks", n_tasks)):
        if not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name}={v!r} must be an integer >= 1")
    chunk_size = n_tasks if chunk_size is None else chunk_size
    if not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
        raise ValueError(f"chunk_size={chunk_size!r} must be an integer >= 1")
    trainer = trainer or make_train(config)
    hyper = config.hyper()
    if state is None:
        ids = jnp.arange(n_seeds) if seed_ids is None else jnp.asarray(seed_ids)
        state = trainer.init(ids)
    elif state.task_index.shape != (n_seeds,):
        raise ValueError(
            f"state has {state.task_index.shape} seeds, but n_seeds={n_seeds}"
        )
    state = devices.shard_leading(state)

    t_start = time.perf_counter()
    state, metrics, compile_s = run_chunks(trainer.run_chunk, state, hyper, n_tasks, chunk_size,
                                           on_chunk, task_axis=1)
    wall = time.perf_counter() - t_start
    return Results(config=config, metrics=metrics, n_seeds=n_seeds, n_tasks=n_tasks,
                   wall_s=wall, compile_s=compile_s, state=state)


def run_chunks(run_chunk, state, hyper, n_tasks: int, chunk_size: int,
               on_chunk: Optional[Callable] = None, task_axis: int = 1):
    """Drives a jitted `run_chunk(state, hyper, k)` over `n_tasks` tasks in chunks.

    Each chunk length is compiled ahead of time (`lower(...).compile()`), so compile time is
    measured apart from run time. Returns (state, metrics concatenated along `task_axis`,
    compile seconds).
    """
    compiled, compile_s, chunks, done = {}, 0.0, [], 0
    while done < n_tasks:
        k = min(chunk_size, n_tasks - done)
        if k not in compiled:
            t0 = time.perf_counter()
            compiled[k] = run_chunk.lower(state, hyper, k).compile()
            compile_s += time.perf_counter() - t0
        t0 = time.perf_counter()
        state, m = compiled[k](state, hyper)
        m = jax.device_get(m)
        dt = time.perf_counter() - t0
        chunks.append(m)
        done += k
        if on_chunk is not None:
            on_chunk(done, m, dt)
    metrics = {key: np.concatenate([c[key] for c in chunks], axis=task_axis) for key in chunks[0]}
    return state, metrics, compile_s


def summarize(res: Results) -> dict:
    """A JSON-able summary: learning (first vs last 200 tasks), bounds, throughput."""
    m = res.metrics
    ret = task_returns(m)
    w = min(200, res.n_tasks)
    c = res.config
    budget = res.n_seeds * res.n_tasks * c.episodes_per_task * c.horizon
    taken = int(np.sum(m["steps"]))
    run_s = max(res.wall_s - res.compile_s, 1e-9)
    meta = m["is_meta"][0]
    out = {
        "env": c.env, "env_kwargs": c.env_kwargs_dict, "method": c.method,
        "n_seeds": res.n_seeds, "n_tasks": res.n_tasks,
        "mean_return_all_tasks": float(ret.mean()),
        "mean_return_all_tasks_per_seed": ret.mean(axis=1).tolist(),
        f"mean_return_first_{w}": float(ret[:, :w].mean()),
        f"mean_return_last_{w}": float(ret[:, -w:].mean()),
        "mean_cost_all_tasks": float(m["cost"].mean()) if "cost" in m else None,
        "wall_s": res.wall_s, "compile_s": res.compile_s, "run_s": run_s,
        "tasks_per_s": res.n_tasks / run_s,
        "env_steps_budget": budget, "env_steps_taken": taken,
        "env_steps_per_s_taken": taken / run_s, "env_steps_per_s_budget": budget / run_s,
    }
    if meta.any():
        last = np.nonzero(meta)[0][-1]
        for k in ("window_cost", "kl", "bound_sqrt", "bound_klinv"):
            out[f"final_{k}_per_seed"] = m[k][:, last].tolist()
        out["n_meta_updates"] = int(meta.sum())
    return out


def save(res: Results, out_dir: str) -> dict:
    """Writes metrics.npz, summary.json and config.json to `out_dir`; returns their paths."""
    os.makedirs(out_dir, exist_ok=True)
    paths = {
        "metrics": os.path.join(out_dir, "metrics.npz"),
        "summary": os.path.join(out_dir, "summary.json"),
        "config": os.path.join(out_dir, "config.json"),
    }
    np.savez_compressed(paths["metrics"], **res.metrics)
    with open(paths["summary"], "w") as f:
        json.dump(summarize(res), f, indent=2)
    with open(paths["config"], "w") as f:
        json.dump(res.config.to_dict(), f, indent=2)
    return paths
