"""The Python API: run a whole experiment (S seeds x T tasks) through the jitted loop, and save
it as a run directory that `pblrl info / plot / certify` read.

    from pblrl_jax.core.config import Config
    from pblrl_jax.runs import experiment
    res = experiment.run(Config(), n_seeds=10, n_tasks=2000)
    experiment.save(res, "runs/demo")

Metrics are numpy arrays with leading axes [S, T] (see `METRIC_DOCS`).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, Optional

import jax.numpy as jnp
import numpy as np

from pblrl_jax.runs import driver
from pblrl_jax.core.config import Config
from pblrl_jax.core.loop import LoopState, Trainer, make_train
from pblrl_jax.core.metrics import METRIC_DOCS, task_returns  # noqa: F401  (re-exported)
from pblrl_jax.core.metrics import summarize as _summarize


@dataclasses.dataclass
class Results:
    config: Config
    metrics: dict
    n_seeds: int
    n_tasks: int
    wall_s: float
    compile_s: float
    state: LoopState


def run(
    config: Config,
    n_seeds: int,
    n_tasks: int,
    chunk_size: Optional[int] = None,
    on_chunk: Optional[Callable[[int, dict, float], None]] = None,
    trainer: Optional[Trainer] = None,
    seed_ids: Optional[np.ndarray] = None,
    state: Optional[LoopState] = None,
    seed_groups=1,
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
      seed_groups: run the seeds in this many groups from threads (`driver.run_chunks`; "auto":
        one per core): faster on a multi-core CPU, equal up to float rounding.
    """
    if isinstance(n_seeds, bool) or not isinstance(n_seeds, (int, np.integer)) or n_seeds < 1:
        raise ValueError(f"n_seeds={n_seeds!r} must be an integer >= 1")
    chunk_size = n_tasks if chunk_size is None else chunk_size
    trainer = trainer or make_train(config)
    if state is None:
        ids = jnp.arange(n_seeds) if seed_ids is None else jnp.asarray(seed_ids)
        state = trainer.init(ids)
    elif state.task_index.shape != (n_seeds,):
        raise ValueError(f"state has {state.task_index.shape} seeds, but n_seeds={n_seeds}")
    hook = None if on_chunk is None else (lambda s, done, m, dt: on_chunk(done, m, dt))
    t0 = time.perf_counter()
    out = driver.run_chunks(trainer, state, config, n_tasks, chunk_size, on_chunk=hook,
                            seed_groups=seed_groups)
    return Results(config=config, metrics=out.metrics, n_seeds=n_seeds, n_tasks=n_tasks,
                   wall_s=time.perf_counter() - t0, compile_s=out.compile_s, state=out.state)


def summarize(res: Results) -> dict:
    """A JSON-able summary of `res` (`metrics.summarize`)."""
    return _summarize(res.config, res.metrics, wall_s=res.wall_s, compile_s=res.compile_s)


def save(res: Results, out_dir: str) -> dict:
    """Writes `res` as a finished run directory (config.yaml, metrics/, summary.json,
    progress.json: the format of `pblrl run`, without checkpoints); returns the summary."""
    from pblrl_jax.runs import metrics_store
    from pblrl_jax.runs.runformat import RunSpec

    spec = RunSpec(config=res.config, seeds=res.n_seeds, tasks=res.n_tasks, chunk=res.n_tasks,
                   checkpoint_every=res.n_tasks, keep=1)
    return metrics_store.write_finished_run(out_dir, spec, res.metrics, res.wall_s, res.compile_s,
                                     header="Saved by pblrl_jax.runs.experiment.save (no checkpoints).")
