"""MAML (Finn et al. 2017) in the lifelong stream, with VPG inner and outer losses.

State: meta-parameters phi (a point). Per task, with E_c = cost_episodes split as
E_a = ceil(E_c / 2) adaptation and E_e = E_c - E_a evaluation episodes:
  1. E_a episodes of phi; one SGD step on the VPG surrogate with lr `maml_lr` gives
     phi' = phi + maml_lr * grad J(phi).
  2. E_e fresh episodes of phi'; the post-adaptation loss is -J(phi'(phi)) on them (trajectories
     fixed), and its gradient w.r.t. phi is accumulated: through the inner update (order 2, the
     default) or with the inner gradient stopped (order 1, as the authors' code did, which is the
     gradient at phi').
  3. finetune_episodes episodes fine-tune phi' by VPG, as in the other methods.
Every N tasks, one optimiser step (meta_optimizer, lr beta) on phi with the window's mean (or
summed) meta-gradient. The per-task budget is E_a + E_e + finetune_episodes, the same as
PB-LRL's cost_episodes + finetune_episodes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from pblrl_jax.costs import trajectory_costs
from pblrl_jax.methods.common import (MethodContext, finetune, init_distribution,
                                      meta_period_done, no_meta_metrics, select)
from pblrl_jax.rollout import Trajectory, rollout
from pblrl_jax.vpg import advantages, make_optimizer, surrogate

ORDERS = (1, 2)


@struct.dataclass
class MAMLState:
    phi: jax.Array  # f32[d]
    opt_state: object
    grad_sum: jax.Array  # f32[d]
    count: jax.Array  # f32[]


def split_episodes(cost_episodes: int) -> tuple[int, int]:
    """(adaptation, evaluation) episodes of MAML's meta phase."""
    n_adapt = -(-cost_episodes // 2)
    return n_adapt, cost_episodes - n_adapt


def init(ctx: MethodContext, cfg, key: jax.Array) -> MAMLState:
    phi = init_distribution(ctx, cfg, key).mu
    opt = make_optimizer(cfg.meta_optimizer)
    return MAMLState(phi=phi, opt_state=opt.init(phi), grad_sum=jnp.zeros_like(phi),
                     count=jnp.float32(0.0))


def adapt(phi, traj: Trajectory, weights, lr, policy, order: int):
    """phi' = phi + lr * grad J(phi) (one inner VPG ascent step); order 1 stops its gradient."""
    g = jax.grad(surrogate)(phi, traj, weights, policy)
    if order == 1:
        g = jax.lax.stop_gradient(g)
    return phi + lr * g


def post_adaptation_loss(phi, traj_a, w_a, traj_e, w_e, lr, policy, order: int):
    """-J(phi'(phi)) on the fixed evaluation trajectories: MAML's outer loss."""
    return -surrogate(adapt(phi, traj_a, w_a, lr, policy, order), traj_e, w_e, policy)


def task_step(ctx: MethodContext, state: MAMLState, key, env_params, task_index, cfg):
    c, fam, policy = cfg, ctx.family, ctx.policy
    n_a, n_e = split_episodes(c.cost_episodes)
    k_a, k_e, k_ft = jax.random.split(key, 3)
    phi = state.phi

    traj_a = rollout(k_a, phi, fam.env, env_params, policy, n_a, c.horizon)
    w_a = advantages(traj_a, c.gamma, c.baseline)
    phi_adapted = adapt(phi, traj_a, w_a, c.maml_lr, policy, c.maml_order)
    traj_e = rollout(k_e, phi_adapted, fam.env, env_params, policy, n_e, c.horizon)
    w_e = advantages(traj_e, c.gamma, c.baseline)
    g = jax.grad(post_adaptation_loss)(phi, traj_a, w_a, traj_e, w_e, c.maml_lr, policy,
                                       c.maml_order)

    _, ft_returns, ft_steps = finetune(ctx, c, k_ft, phi_adapted, env_params,
                                       c.finetune_episodes)

    grad_sum = state.grad_sum + g
    count = state.count + 1.0
    is_meta = meta_period_done(task_index, c.N)
    scale = 1.0 / count if c.grad_reduction == "mean" else 1.0
    opt = make_optimizer(c.meta_optimizer)
    direction, opt_state = opt.update(grad_sum * scale, state.opt_state, phi)
    updated = MAMLState(phi=phi - c.beta * direction, opt_state=opt_state,
                        grad_sum=jnp.zeros_like(phi), count=jnp.float32(0.0))
    kept = state.replace(grad_sum=grad_sum, count=count)
    new_state = select(is_meta, updated, kept)

    metrics = dict(
        cost_returns=jnp.concatenate([traj_a.returns, traj_e.returns]),
        finetune_returns=ft_returns,
        cost=jnp.mean(trajectory_costs(traj_a, fam)),
        steps=jnp.sum(traj_a.lengths) + jnp.sum(traj_e.lengths) + ft_steps,
        **no_meta_metrics(),
    )
    metrics["is_meta"] = is_meta
    return new_state, metrics
