"""The jitted evaluations behind `pblrl certify` and how seeds are spread over cores.

- `heldout_program`: the costs of a distribution on M fresh held-out tasks (called for P_k
  and for P_{k+1}: one executable, the same tasks);
- `posterior_program`: window k's tasks re-created with L fresh thetas of P_{k+1} each (the
  one-window certificate's sample);
- `span_program`: the last n tasks re-created with L fresh thetas of the learned distribution
  each (every span candidate's sample: a shorter span is a suffix of the longest);
- `by_groups`, `group_count`, `span_seed_groups`: one vmapped call cut into seed groups run
  from threads, bit for bit the one call's result;
- `compile_ahead`: a certificate's programs compiled side by side from threads before (and
  while) the first of them runs, each the executable `by_groups` then calls.

Every key comes from a stream of its own (`HELDOUT_STREAM`, `POSTERIOR_STREAM`, `SPAN_STREAM`),
independent of training and of each other (docs/GUARANTEES.md).
"""

from __future__ import annotations

import functools
import threading
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np

from pblrl_jax.core.costs import clipped_fraction, trajectory_costs
from pblrl_jax.core.distributions import sample
from pblrl_jax.core.loop import Trainer, seed_key, task_keys
from pblrl_jax.core.rollout import rollout
from pblrl_jax.runs import seed_groups

HELDOUT_STREAM = 0x7FFF_FFFF
POSTERIOR_STREAM = 0x7FFF_FFFE
SPAN_STREAM = 0x7FFF_FFFD


def episodes(trainer: Trainer, key, dist, params, n_episodes: int | None = None):
    """(mean cost of `n_episodes` (default `cost_episodes`) zero-shot episodes of one
    theta ~ dist on a task, the fraction of their steps whose reward the cost clipped)."""
    cfg = trainer.config
    n_episodes = cfg.cost_episodes if n_episodes is None else n_episodes
    fam, policy = trainer.family, trainer.context.policy
    k_theta, k_roll = jax.random.split(key)
    theta, _ = sample(k_theta, dist)
    traj = rollout(k_roll, theta, fam.env, params, policy, n_episodes, cfg.horizon)
    return jnp.mean(trajectory_costs(traj, fam)), clipped_fraction(traj, fam)


def window_programs(trainer: Trainer, n: int, n_tasks: int, batch: int, L: int):
    """(`heldout_program(trainer, n_tasks, batch)`, `posterior_program(trainer, n, L)`)."""
    return heldout_program(trainer, n_tasks, batch), posterior_program(trainer, n, L)


@functools.lru_cache(maxsize=8)
def heldout_program(trainer: Trainer, n_tasks: int, batch: int):
    """Jitted, vmapped over seeds (cached: one compile per shape, whatever the window's length):
    (seed_id, dist) -> costs f32[M] of `dist` on the seed's M = `n_tasks` held-out tasks
    (`HELDOUT_STREAM`), one theta and `cost_episodes` episodes each, in batches of `batch`.
    The keys depend on the seed only, so P_k and P_{k+1} (two calls of one executable) meet
    the same tasks."""
    cfg = trainer.config
    fam = trainer.family
    n_batches = -(-n_tasks // batch)

    def heldout(seed_id, dist):
        key = jax.random.fold_in(seed_key(cfg.seed, seed_id), HELDOUT_STREAM)

        def one(k):
            k_task, k_ep = jax.random.split(k)
            return episodes(trainer, k_ep, dist, fam.sample_params(k_task))[0]

        keys = jax.random.split(key, n_batches * batch).reshape(n_batches, batch, -1)
        return jax.lax.map(jax.vmap(one), keys).reshape(-1)[:n_tasks]

    return jax.jit(jax.vmap(heldout))


@functools.lru_cache(maxsize=16)
def posterior_program(trainer: Trainer, n: int, L: int):
    """Jitted, vmapped over seeds (cached per shape): (seed_id, loop_key, start, dist) ->
    (costs f32[n, L], clipped fractions f32[n, L], task parameters f32[n]) of window
    [start, start + n) re-created, L fresh thetas of `dist` on each (`POSTERIOR_STREAM`, keyed
    by the task's index), `cost_episodes` zero-shot episodes per theta."""
    cfg = trainer.config
    fam = trainer.family

    def posterior(seed_id, loop_key, start, dist):
        root = jax.random.fold_in(seed_key(cfg.seed, seed_id), POSTERIOR_STREAM)

        def one_task(t):
            params = fam.sample_params(task_keys(loop_key, t)[0])
            costs, clipped = jax.vmap(lambda k: episodes(trainer, k, dist, params))(
                jax.random.split(jax.random.fold_in(root, t), L))
            return costs, clipped, fam.task_param(params)

        return jax.lax.map(one_task, start + jnp.arange(n))

    return jax.jit(jax.vmap(posterior))


@functools.lru_cache(maxsize=8)
def span_program(trainer: Trainer, n: int, L: int, batch: int, n_episodes: int):
    """Jitted, vmapped over seeds: (seed_id, loop_key, start, dist) -> (costs f32[n, L],
    clipped fractions f32[n, L]) of tasks [start, start + n) re-created, L fresh thetas of
    `dist` on each (`SPAN_STREAM`, keyed by the task's index, so a task's costs do not depend
    on how many tasks are evaluated with it), `n_episodes` zero-shot episodes per theta."""
    cfg = trainer.config
    fam = trainer.family

    def costs(seed_id, loop_key, start, dist):
        root = jax.random.fold_in(seed_key(cfg.seed, seed_id), SPAN_STREAM)

        def one_task(t):
            params = fam.sample_params(task_keys(loop_key, t)[0])
            return jax.vmap(lambda k: episodes(trainer, k, dist, params, n_episodes))(
                jax.random.split(jax.random.fold_in(root, t), L))

        return jax.lax.map(one_task, start + jnp.arange(n), batch_size=batch)

    return jax.jit(jax.vmap(costs))


def check_groups(value, n_seeds: int) -> None:
    """Refuses a `--seed-groups` value as `pblrl run` does (`seed_groups.resolve`: "auto" or a
    divisor of the seeds), before any rollout."""
    seed_groups.resolve(value, n_seeds, "--seed-groups")


def group_count(value, n_seeds: int) -> int:
    """The seed groups of one evaluation of `n_seeds` seeds (`seed_groups.for_subset`: adaptive
    N certifies the seeds in subsets of equal window length, which need not divide by G)."""
    return seed_groups.for_subset(value, n_seeds)


def span_seed_groups(value, n_seeds: int, one_seed_per_call: bool = True) -> int:
    """The seed groups of the span evaluation: "auto" is one seed per call where
    `seed_groups.default` splits the seeds at all (a CPU) and the family asks for it
    (`TaskFamily.span_batch`), else `group_count`'s; an integer as `group_count`."""
    if value == seed_groups.AUTO and one_seed_per_call:
        return n_seeds if seed_groups.default(n_seeds) > 1 else 1
    return group_count(value, n_seeds)


def by_groups(program, groups: int, *args):
    """`program(*args)` with every argument's leading (seed) axis cut into `groups` equal parts
    (`seed_groups.split`), each part's call made from its own thread (`seed_groups.Pool`: XLA
    releases the GIL while it runs), the outputs joined in seed order as numpy arrays. A
    vmapped row does not depend on the rows beside it, so the result is the one call's, bit
    for bit (tests/analysis/test_certify.py)."""
    if groups == 1:
        return program(*args)
    with seed_groups.Pool(groups) as pool:
        outs = pool.map(lambda a: jax.device_get(program(*a)), seed_groups.split(args, groups))
    return seed_groups.join(outs, np.concatenate)


_COMPILED: "OrderedDict" = OrderedDict()  # the most recent executables, oldest evicted
_COMPILED_KEEP = 16
_COMPILED_LOCK = threading.Lock()


def _signature(args) -> tuple:
    leaves, tree = jax.tree.flatten(args)
    return tree, tuple((np.shape(x), np.dtype(x.dtype) if hasattr(x, "dtype") else type(x),
                        bool(getattr(x, "weak_type", False))) for x in leaves)


def compiled(program, groups: int, *args):
    """`program` compiled ahead of time at the shapes of one of `args`' `groups` seed groups
    (what `by_groups(program, groups, *args)` calls), kept per (program, shapes) for the
    process as jit's own cache would (`--all`, adaptive N's groups and repeated calls compile
    once). The executable is jit's own for those shapes: the same bits."""
    part = seed_groups.split(args, groups)[0]
    key = (program, _signature(part))
    with _COMPILED_LOCK:
        hit = _COMPILED.get(key)
    if hit is None:
        hit = program.lower(*part).compile()
        with _COMPILED_LOCK:
            _COMPILED[key] = hit
            while len(_COMPILED) > _COMPILED_KEEP:
                _COMPILED.popitem(last=False)
    return hit


def compile_ahead(jobs: dict) -> dict:
    """{name: (program, groups, args)} -> {name: Future of `compiled(program, groups, *args)`},
    each compiled from a thread of its own, all started at once: XLA compiles (or reads the
    persistent cache) without the GIL, so a certificate's programs compile side by side, and
    a later one's compile overlaps the earlier ones' evaluation. Call `.result()` before
    running each."""
    if not jobs:
        return {}
    pool = ThreadPoolExecutor(len(jobs), thread_name_prefix="certify-compile")
    out: dict[str, Future] = {name: pool.submit(compiled, prog, groups, *args)
                              for name, (prog, groups, args) in jobs.items()}
    pool.shutdown(wait=False)
    return out
