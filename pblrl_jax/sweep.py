"""Hyper-parameter sweeps in one call: the grid times the seeds, vmapped and jitted once.

Only the traced hyper-parameters (`TRACED`) can be swept: they are leaves of `Hyper`, so the
grid is one more `vmap` axis over the same compiled program, and each grid point gives the same
metrics as its own run (same seed keys).

    res = run_sweep(Config(), {"N": [25, 50, 100]}, n_seeds=10, n_tasks=2000)
    res.metrics["cost"].shape   # (3, 10, 2000)
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from pblrl_jax import devices
from pblrl_jax.config import Config
from pblrl_jax.experiment import run_chunks
from pblrl_jax.loop import Trainer, make_train

TRACED = ("alpha", "beta", "lam", "delta", "N", "gamma", "maml_lr")


@dataclasses.dataclass
class SweepResults:
    config: Config
    points: list  # [G] dicts {key: value}
    metrics: dict  # arrays [G, S, T, ...]
    n_seeds: int
    n_tasks: int
    wall_s: float
    compile_s: float
    state: object


def parse_grid(specs: list[str]) -> dict:
    """["N=25,50", "beta=0.01,0.03"] -> {"N": [25, 50], "beta": [0.01, 0.03]}."""
    grid = {}
    for spec in specs:
        if "=" not in spec:
            raise ValueError(f"--grid {spec!r}: expected key=v1,v2,...")
        key, values = spec.split("=", 1)
        key = key.strip()
        if key not in TRACED:
            raise ValueError(f"--grid {key!r} cannot be swept in one call; allowed: {TRACED}")
        if key in grid:
            raise ValueError(f"--grid {key!r} given twice")
        out = []
        for v in values.split(","):
            try:
                out.append(int(v) if key == "N" else float(v))
            except ValueError:
                raise ValueError(f"--grid {key}: {v!r} is not a number") from None
        if not out:
            raise ValueError(f"--grid {key}: no values")
        grid[key] = out
    return grid


def grid_points(config: Config, grid: dict) -> list[dict]:
    """The Cartesian product of `grid`, each point validated as a Config."""
    for key in grid:
        if key not in TRACED:
            raise ValueError(f"grid key {key!r} cannot be swept in one call; allowed: {TRACED}")
    keys = list(grid)
    points = [dict(zip(keys, vals)) for vals in itertools.product(*(grid[k] for k in keys))]
    for p in points:
        config.replace(**p)  # raises with the key, the value and what is allowed
    return points


def run_sweep(
    config: Config,
    grid: dict,
    n_seeds: int,
    n_tasks: int,
    chunk_size: Optional[int] = None,
    on_chunk: Optional[Callable[[int, dict, float], None]] = None,
    trainer: Optional[Trainer] = None,
) -> SweepResults:
    """Runs every grid point x `n_seeds` seeds x `n_tasks` tasks in one jitted, vmapped call."""
    points = grid_points(config, grid)
    trainer = trainer or make_train(config)
    hypers = [config.replace(**p).hyper() for p in points]
    hyper = jax.tree.map(lambda *xs: jnp.stack(xs), *hypers)
    g = len(points)
    state = trainer.init(jnp.arange(n_seeds))
    state = jax.tree.map(lambda x: jnp.broadcast_to(x, (g,) + x.shape), state)
    # Shard the grid axis if it divides over the devices, else the seed axis.
    n_dev = len(jax.devices())
    state = devices.shard_leading(state, axis=0 if g % n_dev == 0 else 1)
    chunk_size = n_tasks if chunk_size is None else chunk_size
    t_start = time.perf_counter()
    state, metrics, compile_s = run_chunks(trainer.run_chunk_grid, state, hyper, n_tasks,
                                           chunk_size, on_chunk, task_axis=2)
    return SweepResults(config=config, points=points, metrics=metrics, n_seeds=n_seeds,
                        n_tasks=n_tasks, wall_s=time.perf_counter() - t_start,
                        compile_s=compile_s, state=state)
