"""Spreading the seed (or grid) axis over all local devices with `jax.sharding`.

On one device everything is a no-op. With D devices, the leading axis of the loop state is
sharded over a 1-D `Mesh` named "batch" with `NamedSharding(mesh, P("batch"))` when its size is
a multiple of D; `jit` then runs each device's slice of seeds in parallel and keeps the metrics
sharded the same way. Several hosts: call `initialize_distributed()` first on every host (it
wraps `jax.distributed.initialize`, which reads the coordinator address, process count and id
from its arguments or the cluster environment), then run the same program on every host.
"""

from __future__ import annotations

import math
import os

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


SEEDS_PER_GROUP = 5  # measured best on 2 CPU cores (docs/RESULTS.md, "Scaling in seeds")


def cores() -> int:
    """CPU cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def default_seed_groups(n_seeds: int) -> int:
    """Seed groups for `seed_groups: auto`: on one CPU device, groups of about SEEDS_PER_GROUP
    seeds and at least one group per core (the smallest divisor of S that is >= both
    S / SEEDS_PER_GROUP and the cores, or S); elsewhere 1 (devices shard instead).

    One jitted call keeps XLA's CPU runtime near one core (its per-op work is too small to
    spread); groups dispatched from threads use all cores, and smaller groups pad less (each
    group's while-loops stop when its own episodes end).
    """
    if n_seeds < 1 or len(jax.devices()) > 1 or jax.default_backend() != "cpu":
        return 1
    want = max(cores(), -(-n_seeds // SEEDS_PER_GROUP))
    # The divisors in pairs (g, S / g) up to sqrt(S): a huge S costs sqrt(S) steps, not S.
    divisors = {d for g in range(1, math.isqrt(n_seeds) + 1) if n_seeds % g == 0
                for d in (g, n_seeds // g)}
    return min(g for g in divisors if g >= want or g == n_seeds)
