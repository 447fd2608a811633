"""The idle fraction of the masked batch: of the lane-steps a rollout's while_loop executes, the
share spent on episodes that have already ended.

A masked rollout (`pblrl_jax.core.rollout`, envs that terminate) steps all of its lanes (episodes x
the seeds of one seed group, vmapped) until the last one ends, in blocks of 20 steps, so every
lane executes ceil(max length / 20) * 20 steps. This script restores a run's checkpoint, draws
thetas from each seed's current distribution P on fresh tasks, and runs the loop's two kinds
of rollout the way a seed group does (`--group` seeds at once): the cost rollout
(`cost_episodes` episodes per seed) and a fine-tuning rollout (`episodes_per_update` episodes
per seed, the zero-shot theta). It prints, per kind, the useful steps (the episodes' lengths),
the executed lane-steps and the idle fraction 1 - useful / executed, as one JSON line each:

    python benchmarks/masked_batch.py runs/protocol               # CartPole-Goal, late training
    python benchmarks/masked_batch.py runs/fig4/pblrl --tasks 20  # LunarLander-Goal

An idle lane-step costs what a live one does on a CPU (the lanes are one SIMD batch) unless the
env makes it cheaper: the rollout parks an ended episode's state at its reset state, which
LunarLander steps without its contact sweeps when no live lane of the batch touches the ground.
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from pblrl_jax.runs.start import load_checkpoint
from pblrl_jax.core.distributions import sample
from pblrl_jax.core.rollout import rollout

BLOCK = 20  # the masked rollout's steps per while_loop iteration (`rollout`'s default)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dir", help="a PB-LRL run directory with a checkpoint")
    ap.add_argument("--tasks", type=int, default=50, help="fresh tasks per seed (default 50)")
    ap.add_argument("--group", type=int, default=5, help="seeds per seed group (default 5)")
    a = ap.parse_args()
    spec, trainer, state, done = load_checkpoint(a.dir, None)
    c, fam, policy = trainer.config, trainer.family, trainer.context.policy
    dist = state.method.dist
    n_seeds = dist.mu.shape[0]
    group = min(a.group, n_seeds)

    def lengths(key, d, n_episodes):
        k_task, k_theta, k_roll = jax.random.split(key, 3)
        theta, _ = sample(k_theta, d)
        traj = rollout(k_roll, theta, fam.env, fam.sample_params(k_task), policy, n_episodes,
                       c.horizon, block=BLOCK)
        return traj.lengths

    # Task t of every group draws from the same keys; one call per group covers all its tasks.
    keys = jax.vmap(lambda t: jax.random.split(jax.random.fold_in(jax.random.key(12345), t),
                                               group))(jnp.arange(a.tasks))  # [tasks, group]
    out = {}
    for kind, n_ep in (("cost", c.cost_episodes), ("finetune", c.episodes_per_update)):
        # vmap over the tasks of one call, and within a task over the seeds of a group (the
        # group's rollout is one batch, as in the loop)
        fn = jax.jit(jax.vmap(jax.vmap(lambda k, d: lengths(k, d, n_ep)), in_axes=(0, None)))
        useful = executed = 0
        for g0 in range(0, n_seeds - group + 1, group):
            d = jax.tree.map(lambda x: x[g0:g0 + group], dist)
            ln = np.asarray(fn(keys, d))  # [tasks, group, episodes]
            useful += int(ln.sum())
            padded = -(-ln.max(axis=(1, 2)) // BLOCK) * BLOCK  # per task: the group's steps
            executed += int((ln[0].size * padded).sum())
        out[kind] = {"run": a.dir, "tasks_done": int(done), "rollout": kind,
                     "lanes": group * n_ep, "tasks": a.tasks, "useful_steps": useful,
                     "executed_lane_steps": executed, "idle_fraction": 1 - useful / executed,
                     "mean_length": useful / (a.tasks * (n_seeds // group) * group * n_ep)}
        print(json.dumps(out[kind]))


if __name__ == "__main__":
    main()
