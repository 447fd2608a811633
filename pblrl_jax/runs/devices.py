"""Spreading the seed (or grid) axis over all local devices with `jax.sharding`.

On one device everything is a no-op. With D devices, the leading axis of the loop state is
sharded over a 1-D `Mesh` named "batch" with `NamedSharding(mesh, P("batch"))` when its size is
a multiple of D; `jit` then runs each device's slice of seeds in parallel and keeps the metrics
sharded the same way. Several processes (hosts): `pblrl run/resume/sweep --distributed`, or
`initialize_distributed()` first in every process (it wraps `jax.distributed.initialize`, which
reads the coordinator address, process count and id from its arguments or the cluster
environment), then the same program in every process; `to_host`, `broadcast`, `any_process`
and `gather_hosts` are the collectives the driver, the runner and the checkpoints use (process
0 writes the files; each process its own shards of a checkpoint, found with `held_rows`).
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P


def initialize_distributed(**kwargs) -> None:
    """Joins a multi-host run (`jax.distributed.initialize(**kwargs)`: the coordinator address,
    process count and id from `kwargs` or the cluster's environment, SLURM and Open MPI
    included). On CPU the processes' collectives go through gloo."""
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU devices only
    jax.distributed.initialize(**kwargs)


def multi_process() -> bool:
    """Whether this is one of several processes of a `jax.distributed` run (without starting
    a backend when it is not)."""
    return jax.distributed.is_initialized() and jax.process_count() > 1


def is_primary() -> bool:
    """Process 0 of a multi-process run (or the only process): the one that writes files."""
    return not multi_process() or jax.process_index() == 0


def to_host(tree):
    """`tree` as numpy arrays, whole, on every process: `jax.device_get` on one process, and
    `multihost_utils.process_allgather` of each array that spans several processes' devices (a
    collective: every process calls it at the same point); an array this process holds whole
    is only fetched."""
    if not multi_process():
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(jax.device_get(x))  # this process holds it whole already

    return jax.tree.map(one, tree)


def any_process(flag: bool) -> bool:
    """Whether `flag` is true on any process (`flag` itself on one process). A collective."""
    if not multi_process():
        return bool(flag)
    from jax.experimental import multihost_utils

    return bool(np.any(multihost_utils.process_allgather(np.int32(bool(flag)))))


def broadcast(tree):
    """Process 0's value of `tree` (numpy leaves of the same shapes on every process) on every
    process; `tree` itself on one process. A collective."""
    if not multi_process():
        return tree
    from jax.experimental import multihost_utils

    return jax.tree.map(np.asarray, multihost_utils.broadcast_one_to_all(tree))


def gather_hosts(x: np.ndarray) -> np.ndarray:
    """[P, *x.shape]: every process's own `x` (same shape and dtype on each), in process
    order, on every process; x[None] on one process. A collective."""
    if not multi_process():
        return np.asarray(x)[None]
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(np.asarray(x), tiled=False))


def held_rows(x) -> list[tuple[int, np.ndarray]]:
    """[(first row, block)]: the blocks of `x`'s rows (its axis 0; a scalar is one row) that
    this process holds, as numpy arrays without a transfer between processes; the whole of
    `x` when it is fully addressable (one process, or a local array)."""
    if not isinstance(x, jax.Array) or x.is_fully_addressable:
        a = np.asarray(jax.device_get(x))
        return [(0, a if a.ndim else a[None])]
    out, seen = [], set()
    for shard in x.addressable_shards:
        rows = shard.index[0] if shard.index else slice(None)
        start = rows.indices(x.shape[0] if x.ndim else 1)[0]
        if start not in seen:  # a replicated shard: once
            seen.add(start)
            a = np.asarray(shard.data)
            out.append((start, a if a.ndim else a[None]))
    return out


def local_row(x, i: int):
    """Row `i` of `x` as numpy if this process holds it, else None (never a collective)."""
    for start, block in held_rows(x):
        if start <= i < start + block.shape[0]:
            return block[i - start]
    return None


def whole_here(x) -> np.ndarray:
    """`x` as numpy from this process's devices alone: an array replicated over every
    process (each holds it whole) or a fully addressable one."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        return np.asarray(x.addressable_data(0))
    return np.asarray(jax.device_get(x))


def batch_mesh() -> Mesh:
    """A 1-D mesh named "batch" over all devices."""
    return Mesh(np.array(jax.devices()), ("batch",))


def replicated() -> NamedSharding:
    """Every device holds the whole array (on several processes: each reads it whole)."""
    return NamedSharding(batch_mesh(), P())


def shard_leading(tree, axis: int = 0):
    """Places `tree` with its axis `axis` sharded over all devices (replicated if it does not
    divide evenly, or on one device)."""
    devices = jax.devices()
    leaves = jax.tree.leaves(tree)
    if len(devices) == 1 or not leaves:
        return tree
    size = leaves[0].shape[axis]
    if size % len(devices):
        return tree
    mesh = batch_mesh()
    spec = P(*([None] * axis + ["batch"]))
    if multi_process():  # each process places its own shards of the whole tree it holds
        tree = jax.tree.map(lambda x: x if isinstance(x, jax.Array) and not
                            x.is_fully_addressable else np.asarray(x), tree)  # placed already
    return jax.device_put(tree, NamedSharding(mesh, spec))


def cores() -> int:
    """CPU cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return os.cpu_count() or 1
