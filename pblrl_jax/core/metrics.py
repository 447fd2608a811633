"""What the loop records per seed and task, and the summary of a run computed from it.

Metrics are numpy arrays with leading axes [S, T] (`METRIC_DOCS`).
"""

from __future__ import annotations

from typing import Optional

import numpy as np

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
    "finite": "bool[S, T] whether every float of the method's state is finite after the task "
              "(False: diverged; `pblrl run` stops there)",
}
# Only with the PB-LRL options of docs/EXTENSIONS.md (NaN where is_meta is False):
OPTION_METRIC_DOCS = {
    "window_n": "f32[S, T] adaptive_n: tasks in the window the meta update closed (its bound's N)",
    "meta_steps_taken": "f32[S, T] meta_steps > 1: steps taken, the exact one included (1..K)",
    "meta_ess_first": "f32[S, T] meta_steps > 1: ESS / n of the window's importance weights "
                      "after the exact step",
    "meta_ess": "f32[S, T] meta_steps > 1: ESS / n at the distribution the update moved to",
    "meta_is_cost": "f32[S, T] meta_steps > 1: importance-sampled window cost there",
}
META_KEYS = ("window_cost", "kl", "bound_sqrt", "bound_klinv")
# The declared shape of one task's metric, as a method's task_step returns it (one seed; the
# loop stacks them into [S, T, ...]): (dtype kind, rank). "f" float, "i" integer, "b" bool;
# episode returns are f32[E], E the method's own episode count. Checked before a plug-in
# method runs (`loop.check_step`).
STEP_METRICS = {"cost_returns": ("f", 1), "finetune_returns": ("f", 1), "steps": ("i", 0),
                "is_meta": ("b", 0), **{k: ("f", 0) for k in ("cost",) + META_KEYS},
                **{k: ("f", 0) for k in OPTION_METRIC_DOCS}}
STEP_RETURNS = ("cost_returns", "finetune_returns")  # at least one of them
STEP_REQUIRED = ("steps",)


def last_meta_index(is_meta: np.ndarray) -> np.ndarray:
    """i64[S]: each seed's last task with a meta update, from bool[S, T] (every row needs one);
    with adaptive N the seeds' windows end on different tasks."""
    is_meta = np.asarray(is_meta)
    return is_meta.shape[1] - 1 - np.argmax(is_meta[:, ::-1], axis=1)


def task_returns(metrics: dict) -> np.ndarray:
    """f32[S, T]: the mean return over all of a task's episodes (the training return)."""
    parts = [metrics[k] for k in ("cost_returns", "finetune_returns")
             if k in metrics and metrics[k].shape[-1] > 0]
    return np.concatenate(parts, axis=-1).mean(axis=-1)


def _intervals(name: str, per_seed: np.ndarray) -> dict:
    from pblrl_jax.core.intervals import interval

    d = interval(per_seed)
    return {f"{name}_mean": d["mean"], f"{name}_mean_ci95": d["mean_ci95"],
            f"{name}_iqm": d["iqm"], f"{name}_iqm_ci95": d["iqm_ci95"]}


def summarize(config, metrics: dict, wall_s: float, compile_s: float) -> dict:
    """A JSON-able summary: learning (first vs last 200 tasks), bounds, throughput.

    Args:
      config: the run's `Config`.
      metrics: arrays [S, T, ...] of tasks 0..T-1.
      wall_s, compile_s: seconds in all and compiling.
    """
    m = metrics
    ret = task_returns(m)
    n_seeds, n_tasks = ret.shape
    # First and last 200 tasks (the paper's windows); a shorter run compares its halves.
    w = min(200, max(1, n_tasks // 2))
    c = config
    budget = n_seeds * n_tasks * c.episodes_per_task * c.horizon
    taken = int(np.sum(m["steps"])) if "steps" in m else 0
    run_s = max(wall_s - compile_s, 1e-9)
    meta = m["is_meta"] if "is_meta" in m else np.zeros(ret.shape, bool)
    out = {
        "env": c.env, "env_kwargs": c.env_kwargs_dict, "method": c.method,
        "n_seeds": n_seeds, "n_tasks": n_tasks,
        "mean_return_all_tasks": float(ret.mean()),
        "mean_return_all_tasks_per_seed": ret.mean(axis=1).tolist(),
        f"mean_return_first_{w}": float(ret[:, :w].mean()),
        f"mean_return_last_{w}": float(ret[:, -w:].mean()),
        "mean_cost_all_tasks": float(m["cost"].mean()) if "cost" in m else None,
        # Interval estimates over the seeds (intervals.py): 95% bootstrap intervals of the mean
        # and of the interquartile mean of the per-seed mean returns.
        **_intervals("return_all", ret.mean(axis=1)),
        **_intervals(f"return_first{w}", ret[:, :w].mean(axis=1)),
        **_intervals(f"return_last{w}", ret[:, -w:].mean(axis=1)),
        "wall_s": wall_s, "compile_s": compile_s, "run_s": run_s,
        "tasks_per_s": n_tasks / run_s,
        "env_steps_budget": budget, "env_steps_taken": taken,
        "env_steps_per_s_taken": taken / run_s, "env_steps_per_s_budget": budget / run_s,
    }
    if meta.any(axis=1).all():
        last = last_meta_index(meta)
        rows = np.arange(n_seeds)
        for k in META_KEYS + (("window_n",) if "window_n" in m else ()):
            out[f"final_{k}_per_seed"] = m[k][rows, last].tolist()
        counts = meta.sum(axis=1)
        out["n_meta_updates"] = int(counts[0]) if (counts == counts[0]).all() else counts.tolist()
    if "window_n" in m:
        out["mean_window_n"] = float(np.nanmean(m["window_n"]))
    return out


def chunk_stats(m: dict, dt: float, healthy=None) -> dict:
    """The chunk's mean return and cost over the `healthy` seeds (bool[S]; all by default),
    its env steps over all of them (they were all taken)."""
    import numpy as np


    steps = int(np.sum(m["steps"])) if "steps" in m else 0
    if healthy is not None:
        m = {k: v[healthy] for k, v in m.items()}
    ret = task_returns(m)
    out = {"mean_return": float(ret.mean()), "env_steps": steps,
           "env_steps_per_s": steps / max(dt, 1e-9), "tasks_per_s": ret.shape[1] / max(dt, 1e-9)}
    if "cost" in m:
        out["mean_cost"] = float(np.mean(m["cost"]))
    return out

def last_meta(m: dict, offset: int, healthy=None) -> Optional[dict]:
    import numpy as np


    if healthy is not None:
        m = {k: v[healthy] for k, v in m.items()}
    if "is_meta" not in m or not np.all(np.any(m["is_meta"], axis=1)):
        return None
    j = last_meta_index(m["is_meta"])
    rows = np.arange(j.shape[0])
    out = {"task": offset + int(j.max()) + 1}
    for k in META_KEYS + (("window_n",) if "window_n" in m else ()):
        # Methods without a bound (MAML) record NaN there: leave the key out, not a NaN.
        if k in m and not np.all(np.isnan(m[k][rows, j])):
            out[k] = float(np.nanmean(m[k][rows, j]))
    return out
