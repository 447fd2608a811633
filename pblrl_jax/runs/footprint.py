"""A run's memory and disk footprint, estimated before anything is allocated or compiled, so that
`pblrl run --tasks 1000000000000` or `--seeds 100000000` is one refusal line instead of a
machine that swaps for minutes (XLA's allocations do not return to Python for SIGINT).

The estimate is simple, an upper bound of the run's own data rather than a measurement:

  memory = RUNTIME_BYTES                     JAX/XLA, the compiled programs, Python
         + 3 x S x state                     the loop state in and out of a chunk, and the
                                             checkpoint's host copy (orbax saves asynchronously)
         + 3 x S x K x per_task              a chunk's metrics: on the device, on the host, and
                                             joined over the seed groups
         + S x work                          one task's rollouts (E episodes x horizon x
                                             (obs + action + 4) f32) and E per-episode
                                             gradients (at most the state's size each)
         + 8 x ceil(T / K)                   the driver's chunk plan, a Python list
  disk   = T_left x S x per_task + 256 B per array and chunk (npz headers)
         + (keep + 1) x (S x state + 64 KiB) checkpoints kept, and the one being written

where S = seeds, K = chunk, T = tasks, T_left the tasks still to run, E the most episodes a
task runs at once, state = the per-seed `LoopState` bytes (`jax.eval_shape` of the trainer's
init for one seed: exact, and nothing allocated), per_task = 4 bytes x (cost_episodes +
finetune_episodes + every scalar metric in `metrics.METRIC_DOCS` and `OPTION_METRIC_DOCS`).

The limits are the memory available now (/proc/meminfo's MemAvailable, or the cgroup's
memory.max less memory.current where that is lower; os.sysconf elsewhere) and the free space
of the file system the run directory is on (`shutil.disk_usage` of its nearest existing
ancestor). The host's memory only: on an accelerator the state and a chunk's metrics also
live in device memory, which is not checked here.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
from typing import Optional

from pblrl_jax.runs.errors import ConfigError

RUNTIME_BYTES = 256 << 20  # JAX/XLA and a compiled run_chunk: bench's 1-seed peak RSS is ~370 MiB
CHECKPOINT_OVERHEAD = 64 << 10  # orbax's metadata, zarr headers, our JSON meta, per checkpoint
NPZ_HEADER = 256  # zip entry + .npy header, per array per chunk file


@dataclasses.dataclass(frozen=True)
class Footprint:
    memory: int  # bytes
    disk: int  # bytes
    state_per_seed: int
    metrics_per_task: int  # bytes per task per seed
    advice: str = ""  # the setting whose term dominates the memory: "fewer seeds", ...


def fmt(n: float) -> str:
    """Bytes as a short human figure: 512 B, 3.2 MiB, 1.5 TiB."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024 or unit == "PiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} PiB"  # pragma: no cover


def state_bytes(trainer) -> int:
    """Bytes of one seed's LoopState, from `jax.eval_shape` (traces init; allocates nothing)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    shapes = jax.eval_shape(trainer.init, jax.ShapeDtypeStruct((1,), jnp.int32))
    return int(sum(np.prod(x.shape, dtype=np.int64) * np.dtype(x.dtype).itemsize
                   for x in jax.tree.leaves(shapes)))


def metrics_arrays() -> int:
    """How many metrics arrays a chunk can hold (an upper bound: every option's too)."""
    from pblrl_jax.core.metrics import METRIC_DOCS, OPTION_METRIC_DOCS

    return len(METRIC_DOCS) + len(OPTION_METRIC_DOCS)


def metrics_bytes_per_task(config) -> int:
    """Bytes of metrics one task of one seed records (an upper bound: every option's too; the
    two episode arrays hold cost_episodes and finetune_episodes f32 each, the rest one)."""
    return 4 * (config.cost_episodes + config.finetune_episodes + metrics_arrays() - 2)


def estimate(spec, trainer, tasks_left: Optional[int] = None) -> Footprint:
    """The footprint of `spec` (a RunSpec) run by `trainer`, with `tasks_left` of its tasks
    still to run (default all of them)."""
    cfg = spec.config
    fam = trainer.family
    s, k, t = spec.seeds, spec.chunk, spec.tasks
    left = t if tasks_left is None else max(0, tasks_left)
    state = state_bytes(trainer)
    per_task = metrics_bytes_per_task(cfg)
    episodes = max(cfg.cost_episodes, cfg.episodes_per_update) * max(1, cfg.parallel_tasks)
    work = episodes * (cfg.horizon * (fam.obs_dim + fam.action_dim + 4) * 4 + state)
    n_arrays = metrics_arrays()
    # What grows with which setting, for the refusal's advice.
    parts = {"fewer seeds": 3 * s * state + s * work,
             "a smaller chunk": 3 * s * min(k, t) * per_task,
             "fewer tasks or a larger chunk": 8 * math.ceil(t / k)}
    memory = RUNTIME_BYTES + sum(parts.values())
    disk = (left * s * per_task + math.ceil(left / k) * n_arrays * NPZ_HEADER
            + (spec.keep + 1) * (s * state + CHECKPOINT_OVERHEAD))
    return Footprint(memory=memory, disk=disk, state_per_seed=state, metrics_per_task=per_task,
                     advice=max(parts, key=parts.get))


def available_memory() -> Optional[int]:
    """Bytes of memory available to this process now (None when it cannot tell)."""
    avail = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            pass
    try:  # a container's limit (cgroup v2) may be far below the host's memory
        limit = open("/sys/fs/cgroup/memory.max").read().strip()
        if limit.isdigit():
            used = int(open("/sys/fs/cgroup/memory.current").read().strip())
            avail = min(avail if avail is not None else 1 << 62, int(limit) - used)
    except (OSError, ValueError):
        pass
    return avail


def free_disk(path: str) -> Optional[int]:
    """Free bytes on the file system that holds `path` (or would: its nearest existing
    ancestor); None when it cannot tell."""
    p = os.path.abspath(path)
    while not os.path.exists(p) and os.path.dirname(p) != p:
        p = os.path.dirname(p)
    try:
        return shutil.disk_usage(p).free
    except OSError:
        return None


def check(runs, out: str, label: str = "") -> None:
    """Raises a one-line ConfigError when the runs [(spec, trainer, tasks_left), ...], run one
    after another into `out`, cannot fit: the largest one's memory in the memory available, or
    all of their disk in the free space under `out`."""
    if not runs:
        return
    prints = [(spec, estimate(spec, tr, left)) for spec, tr, left in runs]
    spec, worst = max(prints, key=lambda p: p[1].memory)
    disk = sum(f.disk for _, f in prints)
    where = f"{label}: " if label else ""
    # Of the two limits, the one overrun the more is named: its advice is the one that helps.
    free, mem = free_disk(out), available_memory()
    over_disk = disk / free if free else 0.0
    over_mem = worst.memory / mem if mem else 0.0
    if over_disk > 1 and over_disk >= over_mem:
        what = (f"seeds={spec.seeds} x tasks={spec.tasks}" if len(prints) == 1
                else f"{len(prints)} runs")
        raise ConfigError(
            f"{where}{what} would write ~{fmt(disk)} ({fmt(worst.metrics_per_task)} of metrics "
            f"per task per seed, {spec.keep} checkpoint(s) of "
            f"{fmt(spec.seeds * worst.state_per_seed)}), more than the {fmt(free)} free under "
            f"{os.path.abspath(out)}: allowed fewer tasks or seeds, or another --out")
    if over_mem > 1:
        raise ConfigError(
            f"{where}seeds={spec.seeds}, tasks={spec.tasks}, chunk={spec.chunk} need ~"
            f"{fmt(worst.memory)} of memory ({fmt(worst.state_per_seed)} of loop state and "
            f"{fmt(worst.metrics_per_task)} of metrics per task per seed; docs/RUNNER.md), more "
            f"than the {fmt(mem)} available: allowed {worst.advice}")
