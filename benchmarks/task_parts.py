"""Where one PB-LRL task's time goes, at the loop's shapes: a seed group's seeds vmapped, from a
run's latest checkpoint (late training: long episodes).

Times, best of R calls after compiling, interleaved so that a drifting host moves every part
alike: the whole `task_work` (theta ~ P, the cost rollout and its gradient, the fine-tuning
updates), the cost rollout (`cost_episodes` episodes), one fine-tuning rollout
(`episodes_per_update` episodes), the cost gradient and one fine-tuning gradient
(`vpg.surrogate_grad` over those trajectories). Prints one JSON line:

    python benchmarks/task_parts.py runs/protocol            # CartPole-Goal, the paper protocol
    python benchmarks/task_parts.py runs/fig4/pblrl --group 5 --repeats 20
    python benchmarks/task_parts.py runs/protocol --kernels fast closed   # paired: one line each

The loop runs the same parts once per task per seed group (the fine-tuning parts
finetune_episodes / episodes_per_update times), so task_work x tasks is a run's time per group.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from pblrl_jax.core import vpg
from pblrl_jax.runs.start import load_checkpoint
from pblrl_jax.core.costs import cost_weights
from pblrl_jax.core.distributions import sample
from pblrl_jax.core.loop import make_train
from pblrl_jax.core.methods import pblrl
from pblrl_jax.core.policy import KERNELS
from pblrl_jax.core.rollout import rollout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dir", help="a PB-LRL run directory with a checkpoint")
    ap.add_argument("--group", type=int, default=5, help="seeds vmapped (default 5: a seed group)")
    ap.add_argument("--repeats", type=int, default=15, help="calls per part (default 15)")
    ap.add_argument("--kernels", nargs="+", choices=KERNELS, default=None,
                    help="time the parts with each of these kernels, interleaved in one process "
                         "(default: the run's own)")
    a = ap.parse_args()
    spec, trainer, state, done = load_checkpoint(a.dir, None)
    g = min(a.group, state.task_index.shape[0])
    ms = jax.tree.map(lambda x: x[:g], state.method)
    keys = jax.random.split(jax.random.key(0), 4 * g).reshape(4, g)
    kernels = a.kernels or [trainer.config.kernels]
    parts = {}
    for kern in kernels:
        c = dataclasses.replace(trainer.config, kernels=kern)
        tr = trainer if kern == trainer.config.kernels else make_train(c)
        for name, part in _parts(c, tr.family, tr.context, ms, keys).items():
            parts[(kern, name)] = part
    for f, args in parts.values():  # compiled
        jax.block_until_ready(f(*args))
    ts = {k: [] for k in parts}
    for _ in range(a.repeats):
        for k, (f, args) in parts.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(*args))
            ts[k].append(time.perf_counter() - t0)
    cost_traj = parts[(kernels[0], "cost_gradient")][1][1]
    lengths = np.asarray(jnp.sum(cost_traj.mask, axis=1))  # [g, episodes]
    for kern in kernels:
        mine = {name: v for (k, name), v in ts.items() if k == kern}
        print(json.dumps({
            "run": a.dir, "tasks_done": int(done), "kernels": kern, "seeds_vmapped": g,
            "mean_cost_episode_length": float(lengths.mean()),
            "updates_per_task": trainer.config.finetune_episodes // trainer.config.episodes_per_update,
            **{f"{k}_ms_min": round(1e3 * min(v), 3) for k, v in mine.items()},
            **{f"{k}_ms_median": round(1e3 * float(np.median(v)), 3) for k, v in mine.items()},
        }))


def _parts(c, fam, ctx, ms, keys) -> dict:
    """{part: (jitted function, its arguments)} for one config's kernels."""
    policy = ctx.policy
    params = jax.vmap(fam.sample_params)(keys[0])
    theta = jax.vmap(lambda k, d: sample(k, d)[0])(keys[1], ms.dist)

    def roll(n_episodes):
        return jax.jit(jax.vmap(lambda k, th, p: rollout(k, th, fam.env, p, policy, n_episodes,
                                                         c.horizon)))

    cost_roll, ft_roll = roll(c.cost_episodes), roll(c.episodes_per_update)
    cost_traj = cost_roll(keys[2], theta, params)  # also the rollouts' compile
    ft_traj = ft_roll(keys[3], theta, params)
    cost_w = jax.vmap(lambda t: cost_weights(t, fam))(cost_traj)
    ft_w = jax.vmap(lambda t: vpg.advantages(t, c.gamma, c.baseline))(ft_traj)
    grad = jax.jit(jax.vmap(lambda th, t, w: vpg.surrogate_grad(th, t, w, policy)))
    return {
        "task_work": (jax.jit(jax.vmap(lambda s, k, p: pblrl.task_work(ctx, s, k, p, 0, c))),
                      (ms, keys[2], params)),
        "cost_rollout": (cost_roll, (keys[2], theta, params)),
        "finetune_rollout": (ft_roll, (keys[3], theta, params)),
        "cost_gradient": (grad, (theta, cost_traj, cost_w)),
        "finetune_gradient": (grad, (theta, ft_traj, ft_w)),
    }


if __name__ == "__main__":
    main()
