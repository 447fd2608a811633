"""Spreading the seed (or grid) axis over the devices with `jax.sharding`, and the collectives
of a multi-process run.

On one device everything is a no-op. With D devices in one process, the leading axis of the
loop state is sharded over a 1-D `Mesh` named "batch" with `NamedSharding(mesh, P("batch"))`
when its size is a multiple of D; `jit` then runs each device's slice of seeds in parallel.
Several processes (hosts): `pblrl run/resume/sweep --distributed`, or `initialize_distributed()`
first in every process (`launch.join`: the coordinator, the launch checks, the peers' watch),
then the same program in every process. The state is a global array over every process's
devices, its rows padded to a multiple of the devices where they do not divide (`padded_rows`:
the padding lanes repeat the last seed and are dropped from every result), so S seeds on P
processes run ceil(S / P) lanes each; each process runs its own rows as a local array
(`to_local`, `to_global`: no transfer), so a process's results are those of one process of the
same width. `to_host`, `broadcast`, `any_process` and `gather_hosts` are the collectives the
driver, the runner and the checkpoints use (process 0 writes the files; each process its own
shards of a checkpoint, found with `held_rows`), each marked for the peers' deadline
(`peers.collective`).
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from pblrl_jax.runs import peers


def initialize_distributed(coordinator_address=None, num_processes=None, process_id=None,
                           **kwargs) -> None:
    """Joins a multi-host run (`launch.join`: the coordinator address, process count and id
    from the arguments, the JAX_* environment or the cluster's, SLURM and Open MPI included;
    `bind`, `init_timeout`, `peer_timeout`, `quiet`, `identity` as `pblrl run --distributed`
    has them). On CPU the processes' collectives go through gloo."""
    from pblrl_jax.runs import launch

    launch.join(coordinator_address, num_processes, process_id, **kwargs)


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

    with peers.collective("the gather of a chunk's results"):
        return jax.tree.map(one, tree)


def any_process(flag: bool) -> bool:
    """Whether `flag` is true on any process (`flag` itself on one process). A collective."""
    if not multi_process():
        return bool(flag)
    from jax.experimental import multihost_utils

    with peers.collective("the check for a stop signal"):
        return bool(np.any(multihost_utils.process_allgather(np.int32(bool(flag)))))


def broadcast(tree):
    """Process 0's value of `tree` (numpy leaves of the same shapes on every process) on every
    process; `tree` itself on one process. A collective."""
    if not multi_process():
        return tree
    from jax.experimental import multihost_utils

    with peers.collective("a message from process 0"):
        return jax.tree.map(np.asarray, multihost_utils.broadcast_one_to_all(tree))


def gather_hosts(x: np.ndarray) -> np.ndarray:
    """[P, *x.shape]: every process's own `x` (same shape and dtype on each), in process
    order, on every process; x[None] on one process. A collective."""
    if not multi_process():
        return np.asarray(x)[None]
    from jax.experimental import multihost_utils

    with peers.collective("a checkpoint's digest"):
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


def padded_rows(n: int) -> int:
    """The rows an axis of `n` (seeds) takes when sharded: `n`, or with several processes the
    next multiple of the devices where `n` does not divide over them (padding lanes)."""
    d = len(jax.devices())
    if n % d == 0 or not multi_process():
        return n
    return -(-n // d) * d


def pad_rows(tree, rows: int, axis: int = 0):
    """`tree` with its axis `axis` grown to `rows` by repeating its last entry (the padding
    lanes: they compute what that seed computes, and are dropped)."""
    def one(x):
        n = x.shape[axis]
        if n == rows:
            return x
        xp = jax.numpy if isinstance(x, jax.Array) else np
        last = xp.take(x, xp.asarray([n - 1]), axis=axis)
        return xp.concatenate([x, xp.repeat(last, rows - n, axis=axis)], axis=axis)

    return jax.tree.map(one, tree)


def cut_rows(tree, n: int, axis: int = 0):
    """`tree` (numpy) with its axis `axis` cut to its first `n` rows: the padding dropped."""
    return jax.tree.map(lambda x: x if x.shape[axis] == n else
                        np.take(x, np.arange(n), axis=axis), tree)


def shard_leading(tree, axis: int = 0):
    """Places `tree` with its axis `axis` sharded over all devices. One process: replicated if
    it does not divide evenly (or on one device). Several: padded to `padded_rows` first, so it
    always divides; each process places its own shards of the whole tree it holds (a tree that
    spans the processes already is returned as it is)."""
    devices = jax.devices()
    leaves = jax.tree.leaves(tree)
    if len(devices) == 1 or not leaves:
        return tree
    size = leaves[0].shape[axis]
    if multi_process():
        if any(isinstance(x, jax.Array) and not x.is_fully_addressable for x in leaves):
            return tree  # placed already
        tree = pad_rows(jax.tree.map(np.asarray, tree), padded_rows(size), axis)
    elif size % len(devices):
        return tree
    mesh = batch_mesh()
    spec = P(*([None] * axis + ["batch"]))
    return jax.device_put(tree, NamedSharding(mesh, spec))


def to_local(tree):
    """This process's rows of a global `tree` (sharded by `shard_leading`) as local arrays on
    its own devices, without a transfer: each process then runs its rows as one process would.
    A tree that does not span the processes is returned as it is."""
    if not multi_process():
        return tree

    def one(x):
        if not isinstance(x, jax.Array) or x.is_fully_addressable:
            return x
        shards = sorted(x.addressable_shards, key=lambda s: s.device.id)
        if len(shards) == 1:
            return shards[0].data
        axis = _sharded_axis(x)
        shape = list(x.shape)
        shape[axis] = sum(s.data.shape[axis] for s in shards)
        mesh = Mesh(np.array([s.device for s in shards]), ("batch",))
        spec = P(*([None] * axis + ["batch"]))
        return jax.make_array_from_single_device_arrays(tuple(shape), NamedSharding(mesh, spec),
                                                        [s.data for s in shards])

    return jax.tree.map(one, tree)


def to_global(local, like):
    """The inverse of `to_local`: this process's local arrays (`local`, leaves of the shapes
    `to_local(x)` gives, but for the trailing axes) back as global arrays sharded like the
    corresponding leaves' axis in `like` (a global tree of `shard_leading`), no transfer."""
    if not multi_process():
        return local
    axis = _sharded_axis(jax.tree.leaves(like)[0])
    n_dev, n_local = len(jax.devices()), len(jax.local_devices())
    sharding = NamedSharding(batch_mesh(), P(*([None] * axis + ["batch"])))

    def one(x):
        shape = list(x.shape)
        shape[axis] = x.shape[axis] // n_local * n_dev
        shards = sorted(x.addressable_shards, key=lambda s: s.device.id)
        return jax.make_array_from_single_device_arrays(tuple(shape), sharding,
                                                        [s.data for s in shards])

    return jax.tree.map(one, local)


def _sharded_axis(x) -> int:
    spec = getattr(x.sharding, "spec", ())
    return next((i for i, s in enumerate(spec) if s is not None), 0)


def layout(n: int) -> list[tuple[int, int]]:
    """[(first row, end)] of the rows of an axis of `n` seeds each process holds once
    `shard_leading` placed it (padding lanes included: rows >= n), in process order, read
    from the sharding it gets (no array, no collective). One process: [(0, n)]."""
    if not multi_process():
        return [(0, n)]
    rows = padded_rows(n)
    sharding = NamedSharding(batch_mesh(), P("batch"))
    out: dict = {}
    for device, index in sharding.devices_indices_map((rows,)).items():
        start, stop, _ = index[0].indices(rows)
        a, b = out.get(device.process_index, (start, stop))
        out[device.process_index] = (min(a, start), max(b, stop))
    return [out[p] for p in sorted(out)]


def cores() -> int:
    """CPU cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return os.cpu_count() or 1
