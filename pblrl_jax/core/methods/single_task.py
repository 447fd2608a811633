"""Single-task baseline: every task starts from theta ~ P_init and fine-tunes with VPG.

P_init is drawn once (the same initialisation as PB-LRL's P) and never updated. The method spends
the whole per-task budget (cost_episodes + finetune_episodes) on fine-tuning: it runs no meta
rollouts. Its `cost` is the normalised cost of the first update's episodes (those of the
sampled theta itself, i.e. zero-shot), and it has no meta updates. Only the returns of the
fine-tuning episodes reach it, so for families with per-step reward ranges this reported cost is
the return's cost clipped at the episode level (no bound is computed from it).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from pblrl_jax.core.checks import fail
from pblrl_jax.core.costs import episode_costs
from pblrl_jax.core.distributions import DiagGaussian, sample
from pblrl_jax.core.methods.common import MethodContext, finetune, init_distribution, no_meta_metrics
from pblrl_jax.core.methods.method import Method, MethodConfig


@struct.dataclass
class SingleTaskConfig(MethodConfig):
    """No options of its own; its check: an update's episodes divide the task's budget."""

    def validate(self, run) -> "SingleTaskConfig":
        if run.episodes_per_task % run.episodes_per_update:
            fail("episodes_per_update", run.episodes_per_update,
                 f"a divisor of cost_episodes + finetune_episodes = {run.episodes_per_task} "
                 "for method 'single_task'")
        return self


@struct.dataclass
class SingleTaskState:
    dist: DiagGaussian  # P_init, never updated


def init(ctx: MethodContext, cfg, key: jax.Array) -> SingleTaskState:
    return SingleTaskState(dist=init_distribution(ctx, cfg, key))


def task_work(ctx: MethodContext, state: SingleTaskState, key, env_params, task_index, cfg):
    """The whole task (the state never changes): its metrics."""
    c, fam = cfg, ctx.family
    k_theta, k_ft = jax.random.split(key)
    theta, _ = sample(k_theta, state.dist)
    _, returns, steps = finetune(ctx, c, k_ft, theta, env_params, c.episodes_per_task)
    first = returns[: c.episodes_per_update]
    metrics = dict(
        cost_returns=jnp.zeros((0,), jnp.float32),
        finetune_returns=returns,
        cost=jnp.mean(episode_costs(first, fam.return_bounds)),
        steps=steps,
        **no_meta_metrics(),
    )
    return metrics


def task_fold(ctx: MethodContext, state: SingleTaskState, work, task_index, cfg):
    return state, work


def task_step(ctx: MethodContext, state: SingleTaskState, key, env_params, task_index, cfg):
    return state, task_work(ctx, state, key, env_params, task_index, cfg)


METHOD = Method(name="single_task", init=init, task_step=task_step, options=SingleTaskConfig,
                task_work=task_work, task_fold=task_fold)
