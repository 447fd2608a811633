"""The one chunk driver: runs a `Trainer`'s jitted chunk over T tasks, K tasks per call.

Every caller goes through `run_chunks`: the Python API (`experiment.run`), one-call sweeps
(`sweep.run_sweep`, with `grid=True`) and `pblrl run / resume` (which checkpoints from the
`on_chunk` hook and stops on a signal through `should_stop`). Each distinct chunk length is
compiled ahead of time (`lower(...).compile()`), so compile time is measured apart from run
time. Results do not depend on the chunk size.

Several processes (`jax.distributed`): the seeds are sharded over every process's devices
(padded where they do not divide: `devices.padded_rows`), each process runs its own rows as a
local array, the program one process of that width runs (`devices.to_local`; `Layout`), and
each chunk's metrics are gathered whole onto every process, the padding dropped (a
collective), so every process must make the same calls; `on_chunk` gets the state as a global
array sharded over the processes, padding lanes included (a checkpoint saves each process's
own shards: `checkpoint.Checkpointer`), and so does the result's `state`.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, Optional

import jax
import numpy as np

from pblrl_jax.runs import devices, peers
from pblrl_jax.runs import seed_groups as seed_groups_mod
from pblrl_jax.core.config import Config, traced
from pblrl_jax.core.loop import Trainer


@dataclasses.dataclass
class DriveResult:
    state: object  # the LoopState after the last chunk run
    tasks_done: int  # tasks run by this call (== n_tasks unless should_stop stopped it)
    metrics: Optional[dict]  # concatenated along the task axis (None unless collect=True)
    compile_s: float
    run_s: float


def chunk_plan(n_tasks: int, chunk_size: int) -> list[int]:
    """Chunk lengths covering n_tasks: [K, K, ..., rest]."""
    plan, t = [], 0
    while t < n_tasks:
        plan.append(min(chunk_size, n_tasks - t))
        t += plan[-1]
    return plan


def run_chunks(trainer: Trainer, state, cfg: Config, n_tasks: int, chunk_size: int, *,
               grid: bool = False, collect: bool = True,
               on_compile: Optional[Callable[[int, float], None]] = None,
               on_chunk: Optional[Callable[[object, int, dict, float], None]] = None,
               should_stop: Optional[Callable[[], bool]] = None,
               seed_groups=1) -> DriveResult:
    """Runs `n_tasks` more tasks from `state` in chunks of `chunk_size`.

    Args:
      trainer: `make_train(...)`; `cfg` must have its static fields.
      state: LoopState with leading axis S (or [G, S] with `grid`).
      cfg: the Config to run with: Python numbers, or f32[G] leaves with `grid` (`config.stack`).
      n_tasks, chunk_size: integers >= 1.
      grid: run `trainer.run_chunk_grid` (a grid of configs x seeds) instead of `run_chunk`.
      collect: keep and concatenate every chunk's metrics (the API); False when a hook stores
        them (the CLI writes each chunk to disk).
      on_compile: called as on_compile(chunk_length, seconds) after each compilation.
      on_chunk: called as on_chunk(state, tasks_done_by_this_call, chunk_metrics, seconds).
      should_stop: checked before each chunk; True stops the loop (the state so far returned).
      seed_groups: split the seeds into this many equal groups, each chunk's groups run side by
        side from threads, at most one per core (`seed_groups.resolve`: "auto" or a divisor of
        the seeds). More groups than cores still pays: each group's while-loops stop when its
        own episodes end, so smaller groups pad less (docs/RESULTS.md, "Scaling in seeds"). 1
        (the default) is one call, the reference. XLA vectorises float functions differently
        at different batch widths, so G > 1 equals G = 1 up to float rounding (1 ulp seen in
        `bound_sqrt`; tests/test_driver.py), not bit for bit.

    Several processes: see the module docstring.
    """
    _check_sizes(trainer, n_tasks, chunk_size)
    trainer.check_config(cfg)
    cfg = traced(cfg)
    fn = trainer.run_chunk_grid if grid else trainer.run_chunk
    seed_axis = 1 if grid else 0
    lay = Layout(state, seed_axis)
    cfg = lay.local_config(cfg)
    groups = seed_groups_mod.resolve(seed_groups, lay.n_seeds)
    if lay.multi and groups != 1:  # each group's gather is a collective: one order everywhere
        raise ValueError(f"seed_groups={groups} with {jax.process_count()} processes: several "
                         "processes run the seeds as one group (seed_groups 1)")
    # The groups' states are cut and joined on the host (numpy), then placed as the whole
    # state is (`Layout.place`): no slice or concatenate program is compiled.
    parts = seed_groups_mod.split(lay.local, groups, seed_axis)
    parts = [lay.place(p) for p in parts] if groups > 1 else parts

    def join(trees, concatenate):
        return seed_groups_mod.join(trees, concatenate, seed_axis)

    def whole(trees):
        return trees[0] if len(trees) == 1 else lay.place(join(jax.device_get(trees),
                                                               np.concatenate))

    plan = chunk_plan(n_tasks, chunk_size)
    compiled, compile_s = _compile(fn, parts[0], cfg, plan, on_compile)
    chunks, done, run_s = [], 0, 0.0
    with seed_groups_mod.Pool(groups) as pool:
        for k in plan:
            if should_stop is not None and should_stop():
                break
            t0 = time.perf_counter()

            def one(part, k=k):
                st, mm = compiled[k](part, cfg)
                return st, lay.gather(mm)

            outs = pool.map(one, parts)
            parts = [o[0] for o in outs]
            m = join([o[1] for o in outs], np.concatenate)
            dt = time.perf_counter() - t0
            run_s += dt
            done += k
            if collect:
                chunks.append(m)
            if on_chunk is not None:
                on_chunk(lay.to_global(whole(parts)), done, m, dt)
    metrics = None
    if collect and chunks:
        metrics = {key: np.concatenate([c[key] for c in chunks], axis=seed_axis + 1)
                   for key in chunks[0]}
    return DriveResult(state=lay.to_global(whole(parts)),
                       tasks_done=done, metrics=metrics, compile_s=compile_s, run_s=run_s)


def _compile(fn, part, cfg, plan: list[int], on_compile) -> tuple[dict, float]:
    """({chunk length: compiled chunk}, seconds), each length compiled ahead of time."""
    compiled, compile_s = {}, 0.0
    for k in sorted(set(plan), reverse=True):
        t0 = time.perf_counter()
        with peers.busy(f"compiling the chunk of {k} tasks"):
            compiled[k] = fn.lower(part, cfg, k).compile()
        dt = time.perf_counter() - t0
        compile_s += dt
        if on_compile is not None:
            on_compile(k, dt)
    return compiled, compile_s


def _check_sizes(trainer: Trainer, n_tasks: int, chunk_size: int) -> None:
    for name, v in (("n_tasks", n_tasks), ("chunk_size", chunk_size)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name}={v!r} must be an integer >= 1")
    b = trainer.config.parallel_tasks
    for name, v in (("n_tasks", n_tasks), ("chunk_size", chunk_size)):
        if v % b:
            raise ValueError(f"{name}={v} must be a multiple of parallel_tasks={b}")


class Layout:
    """Where a run's rows are: the state placed over the devices (`devices.shard_leading`: the
    grid axis where it divides over them, else the seeds, padded on several processes), this
    process's rows of it as local arrays (`local`), and the way back: `gather` (a chunk's
    metrics whole on every process, the padding lanes dropped) and `to_global`. The state it
    is given holds the real seeds only (a padded state cannot be told from a real one)."""

    def __init__(self, state, seed_axis: int):
        lead = jax.tree.leaves(state)[0].shape
        self.seed_axis = seed_axis
        self.axis = 0 if seed_axis and lead[0] % len(jax.devices()) == 0 else seed_axis
        self.n_seeds = lead[seed_axis]
        self.n_rows = self.n_seeds if self.axis == seed_axis else lead[self.axis]
        self.multi = devices.multi_process()
        self.placed = devices.shard_leading(state, axis=self.axis)
        self.local = devices.to_local(self.placed)

    def place(self, tree):
        """A tree of host (numpy) or device arrays placed as a one-process state is: over the
        devices along the same axis where it divides (`devices.shard_leading`), else on the
        default device (`jax.device_put`: a transfer, no program compiled). Seed groups only
        (one process)."""
        return jax.device_put(devices.shard_leading(tree, axis=self.axis))

    def local_config(self, cfg):
        """`cfg` for this process's rows: a grid's f32[G] leaves cut to its grid points when
        the grid axis is the one split (several processes), else `cfg` itself."""
        if not self.multi or self.axis != 0 or self.axis == self.seed_axis:
            return cfg
        first = jax.tree.leaves(self.local)[0]
        start = min(s.index[0].indices(self.n_rows)[0]
                    for s in jax.tree.leaves(self.placed)[0].addressable_shards)
        stop = start + first.shape[0]
        return jax.tree.map(lambda x: x[start:stop] if np.ndim(x) and np.shape(x)[0] ==
                            self.n_rows else x, cfg)

    def gather(self, m: dict) -> dict:
        if not self.multi:
            return devices.to_host(m)
        whole = devices.to_host(devices.to_global(m, self.placed))
        return devices.cut_rows(whole, self.n_rows, self.axis)

    def to_global(self, local):
        return devices.to_global(local, self.placed)
