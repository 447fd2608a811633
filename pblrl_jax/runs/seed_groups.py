"""Seed groups, their one home: a run's S seeds are split into G equal groups whose chunks run
side by side from threads (one jitted call keeps XLA's CPU runtime near one core; groups
dispatched from threads use all of them). G is `auto` or an integer; it is resolved when a run
starts, on the machine that runs it (`resolve`), never while a file is parsed. A G that does not
divide S has one meaning everywhere (run, sweep, certify, bench, the Python API): it is refused.
Results equal one group's up to float rounding (XLA vectorises at other widths), bit for bit
for the same G.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Sequence

SEEDS_PER_GROUP = 5  # measured best on 2 CPU cores (docs/RESULTS.md, "Scaling in seeds")
AUTO = "auto"


def parse(v: Any):
    """A `seed_groups` value as "auto" or an integer >= 1 (a string of digits, as a command-line
    flag gives it, counts); None where it is neither."""
    if isinstance(v, str):
        v = v.strip().lower()
        if v == AUTO:
            return AUTO
        v = int(v) if v.isdigit() else v
    ok = isinstance(v, int) and not isinstance(v, bool) and v >= 1
    return v if ok else None


def default(n_seeds: int) -> int:
    """G for `auto`: on one CPU device, groups of about SEEDS_PER_GROUP seeds and at least one
    group per core (the smallest divisor of S that is >= both S / SEEDS_PER_GROUP and the
    cores, or S); elsewhere 1 (the seeds are sharded over the devices instead)."""
    import jax

    from pblrl_jax.runs import devices

    if n_seeds < 1 or len(jax.devices()) > 1 or jax.default_backend() != "cpu":
        return 1
    want = max(devices.cores(), -(-n_seeds // SEEDS_PER_GROUP))
    # The divisors in pairs (g, S / g) up to sqrt(S): a huge S costs sqrt(S) steps, not S.
    divisors = {d for g in range(1, math.isqrt(n_seeds) + 1) if n_seeds % g == 0
                for d in (g, n_seeds // g)}
    return min(g for g in divisors if g >= want or g == n_seeds)


def resolve(value, n_seeds: int, name: str = "seed_groups") -> int:
    """The G a run of `n_seeds` seeds uses: `default(S)` for auto, else `value` itself, which
    must divide S. Raises ValueError naming `name` (the key or flag) and what is allowed."""
    g = parse(value)
    if g is None:
        raise ValueError(f"{name}={value!r} is invalid: allowed an integer >= 1 or auto")
    if g == AUTO:
        return default(n_seeds)
    if n_seeds % g:
        divisors = [d for d in range(1, n_seeds + 1) if n_seeds % d == 0]
        raise ValueError(f"{name}={g} is invalid: allowed auto or a divisor of the {n_seeds} "
                         f"seeds ({', '.join(map(str, divisors[:12]))}"
                         + (", ..." if len(divisors) > 12 else "") + ")")
    return g


def for_subset(value, n_subset: int) -> int:
    """The G of an evaluation over a subset of a run's seeds (certify's seeds of one window
    length under adaptive N), `value` already `resolve`d against all of them: `default` of the
    subset for auto, else the largest divisor of the subset that is <= G (a subset need not
    divide by G; the result does not depend on G, only its speed)."""
    g = parse(value)
    if g is None:
        raise ValueError(f"seed_groups={value!r} is invalid: allowed an integer >= 1 or auto")
    if g == AUTO:
        return default(n_subset)
    return max(d for d in range(1, min(g, n_subset) + 1) if n_subset % d == 0)


def split(tree, groups: int, axis: int = 0) -> list:
    """`tree`'s leaves cut into `groups` equal parts along `axis` (one part: [tree]), on the
    host: numpy views of one `jax.device_get` of the tree. No program is compiled (a slice of a
    jax array is one compiled program per leaf shape and part: 12 for a PB-LRL state in two
    groups); the values are the same bits."""
    import jax
    import numpy as np

    if groups == 1:
        return [tree]
    host = jax.tree.map(np.asarray, jax.device_get(tree))
    size = jax.tree.leaves(host)[0].shape[axis] // groups

    def part(i: int):
        cut = (slice(None),) * axis + (slice(i * size, (i + 1) * size),)
        return jax.tree.map(lambda x: x[cut], host)

    return [part(i) for i in range(groups)]


def join(trees: Sequence, concatenate: Callable, axis: int = 0):
    """The parts of `split` joined back with `concatenate(xs, axis=axis)` (`np.concatenate` on
    the host compiles nothing; `jnp.concatenate` one program per leaf shape)."""
    import jax

    if len(trees) == 1:
        return trees[0]
    return jax.tree.map(lambda *xs: concatenate(xs, axis=axis), *trees)


class Pool:
    """Runs one function over the groups side by side from threads (at most one per core);
    `with Pool(G) as pool: outs = pool.map(fn, parts)`. One group: a plain call."""

    def __init__(self, groups: int):
        from pblrl_jax.runs import devices

        self._pool = ThreadPoolExecutor(min(groups, devices.cores())) if groups > 1 else None

    def map(self, fn: Callable, parts: Sequence) -> list:
        return list(self._pool.map(fn, parts)) if self._pool else [fn(p) for p in parts]

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self._pool is not None:
            self._pool.shutdown()
        return False
