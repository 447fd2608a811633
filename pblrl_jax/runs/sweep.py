"""Hyper-parameter sweeps in one call: the grid times the seeds, vmapped and jitted once.

Only the traced fields of `Config` (`config.TRACED`) can be swept in one call: they are the
pytree's leaves, so the grid is one more `vmap` axis over the same compiled program, and each
grid point gives the same metrics as its own run (same seed keys).

    res = run_sweep(Config(), {"N": [25, 50, 100]}, n_seeds=10, n_tasks=2000)
    res.metrics["cost"].shape   # (3, 10, 2000)
    res = run_sweep(Config(), [{"alpha": 1e-3, "beta": 0.01}, {"alpha": 3e-3, "beta": 0.1}], ...)
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp

from pblrl_jax.runs import driver
from pblrl_jax.core.config import TRACED, Config, grid_product, stack, untraced
from pblrl_jax.core.loop import Trainer, make_train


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
    """["N=25,50", "beta=0.01,0.03"] -> {"N": [25, 50], "beta": [0.01, 0.03]} (the CLI's
    --grid; parsed once, here)."""
    grid = {}
    for spec in specs:
        if "=" not in spec:
            raise ValueError(f"--grid {spec!r}: expected key=v1,v2,...")
        key, values = spec.split("=", 1)
        key = key.strip()
        if untraced([key]):
            raise ValueError(f"--grid {key!r} cannot be swept in one call; allowed: {TRACED}")
        if key in grid:
            raise ValueError(f"--grid {key!r} given twice")
        out = []
        for v in values.split(","):
            try:
                out.append(int(v) if key == "N" else float(v))
            except ValueError:
                raise ValueError(f"--grid {key}: {v!r} is not a number") from None
        grid[key] = out
    return grid


def grid_points(config: Config, grid) -> list[dict]:
    """The points of `grid`: a mapping's Cartesian product ({key: [values]}), or a list of
    points [{key: value}] taken as given; each point validated as a Config."""
    points = list(grid) if isinstance(grid, (list, tuple)) else grid_product(grid)
    for p in points:
        for key in untraced(p):
            raise ValueError(f"grid key {key!r} cannot be swept in one call; allowed: "
                             f"{TRACED}")
        config.replace(**p)  # raises with the key, the value and what is allowed
    return points


def run_configs(configs: list[Config], n_seeds: int, n_tasks: int,
                chunk_size: Optional[int] = None, trainer: Optional[Trainer] = None,
                on_chunk: Optional[Callable] = None, seed_ids=None) -> driver.DriveResult:
    """G configs that differ only in traced fields x `n_seeds` seeds in one jitted call
    (`seed_ids`: i32[n_seeds], default 0..n_seeds-1)."""
    cfg = stack(configs)
    trainer = trainer or make_train(configs[0])
    state = trainer.init(jnp.arange(n_seeds) if seed_ids is None else jnp.asarray(seed_ids))
    state = jax.tree.map(lambda x: jnp.broadcast_to(x, (len(configs),) + x.shape), state)
    return driver.run_chunks(trainer, state, cfg, n_tasks, chunk_size or n_tasks, grid=True,
                             on_chunk=on_chunk)


def run_sweep(
    config: Config,
    grid,
    n_seeds: int,
    n_tasks: int,
    chunk_size: Optional[int] = None,
    on_chunk: Optional[Callable[[int, dict, float], None]] = None,
    trainer: Optional[Trainer] = None,
) -> SweepResults:
    """Runs every grid point x `n_seeds` seeds x `n_tasks` tasks in one jitted, vmapped call.
    `grid`: {key: [values]} (their product) or a list of points [{key: value}]."""
    points = grid_points(config, grid)
    hook = None if on_chunk is None else (lambda s, done, m, dt: on_chunk(done, m, dt))
    t0 = time.perf_counter()
    out = run_configs([config.replace(**p) for p in points], n_seeds, n_tasks, chunk_size,
                      trainer or make_train(config), hook)
    return SweepResults(config=config, points=points, metrics=out.metrics, n_seeds=n_seeds,
                        n_tasks=n_tasks, wall_s=time.perf_counter() - t0,
                        compile_s=out.compile_s, state=out.state)
