"""Spreading the seed (or grid) axis over all local devices with `jax.sharding`.

On one device everything is a no-op. With D devices, the leading axis of the loop state is
sharded over a 1-D `Mesh` named "batch" with `NamedSharding(mesh, P("batch"))` when its size is
a multiple of D; `jit` then runs each device's slice of seeds in parallel and keeps the metrics
sharded the same way. Several hosts: call `initialize_distributed()` first on every host (it
wraps `jax.distributed.initialize`, which reads the coordinator address, process count and id
from its arguments or the cluster environment), then run the same program on every host.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P


def initialize_distributed(**kwargs) -> None:
    """Joins a multi-host run (`jax.distributed.initialize(**kwargs)`)."""
    jax.distributed.initialize(**kwargs)


def batch_mesh() -> Mesh:
    """A 1-D mesh named "batch" over all devices."""
    return Mesh(np.array(jax.devices()), ("batch",))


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
    return jax.device_put(tree, NamedSharding(mesh, spec))
