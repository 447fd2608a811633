"""PB-LRL (Algorithm 1 of the paper) as an (init, task_step) pair over one state pytree.

Per task: theta ~ P; `cost_episodes` episodes of theta give the normalised cost c and its
gradient w.r.t. (mu, log_var) by the reparameterisation; a copy of theta is fine-tuned by VPG
for `finetune_episodes` episodes and thrown away. Every N tasks: one optimiser step on the
PAC-Bayes bound B(P) = mean window cost + sqrt((KL(P||P0) + ln(2 sqrt(N)/delta)) / (2N)), using
the recorded cost gradients (mean or sum over the window) plus the exact gradient of the
regulariser; then the prior EMA P0 <- (1 - lambda) P0 + lambda P. The bound reported for the
window uses the P that generated its costs and the prior fixed before its tasks were seen.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from pblrl_jax import bounds
from pblrl_jax.costs import cost_weights, trajectory_costs
from pblrl_jax.distributions import DiagGaussian, ema, kl, reparameterize
from pblrl_jax.methods.common import (MethodContext, finetune, init_distribution,
                                      meta_period_done, select)
from pblrl_jax.rollout import rollout
from pblrl_jax.vpg import make_optimizer, surrogate_grad


@struct.dataclass
class Window:
    """Accumulators of the current window of N tasks."""

    grad: DiagGaussian  # sum of the tasks' cost gradients w.r.t. (mu, log_var)
    cost_sum: jax.Array  # f32[]
    count: jax.Array  # f32[]


@struct.dataclass
class LastWindow:
    """What the last closed window's bound was computed from (for held-out certificates).

    `dist` generated the window's costs and `prior` was fixed before its tasks; `n` is 0 until
    the first meta update.
    """

    dist: DiagGaussian
    prior: DiagGaussian
    cost: jax.Array  # f32[] mean cost of the window
    n: jax.Array  # f32[] tasks in the window


@struct.dataclass
class PBLRLState:
    dist: DiagGaussian  # default policy P
    prior: DiagGaussian  # prior P0
    opt_state: object
    window: Window
    last_window: LastWindow


def _zeros_like_dist(d: DiagGaussian) -> DiagGaussian:
    return jax.tree.map(jnp.zeros_like, d)


def init(ctx: MethodContext, cfg, key: jax.Array) -> PBLRLState:
    dist = init_distribution(ctx, cfg, key)
    opt = make_optimizer(cfg.meta_optimizer)
    return PBLRLState(
        dist=dist, prior=dist, opt_state=opt.init(dist),
        window=Window(grad=_zeros_like_dist(dist), cost_sum=jnp.float32(0.0), count=jnp.float32(0.0)),
        last_window=LastWindow(dist=dist, prior=dist, cost=jnp.float32(0.0), n=jnp.float32(0.0)),
    )


def task_step(ctx: MethodContext, state: PBLRLState, key, env_params, task_index, cfg):
    c = cfg
    fam, policy = ctx.family, ctx.policy
    k_eps, k_cost, k_ft = jax.random.split(key, 3)

    eps = jax.random.normal(k_eps, state.dist.mu.shape)
    theta = reparameterize(state.dist, eps)
    traj = rollout(k_cost, theta, fam.env, env_params, policy, c.cost_episodes, c.horizon)
    cost = jnp.mean(trajectory_costs(traj, fam))
    w = cost_weights(traj, fam)
    g_theta = surrogate_grad(theta, traj, w, policy)
    # Chain rule through theta = mu + exp(log_var / 2) * eps.
    g = DiagGaussian(mu=g_theta, log_var=g_theta * eps * state.dist.std * 0.5)

    _, ft_returns, ft_steps = finetune(ctx, c, k_ft, theta, env_params, c.finetune_episodes)

    window = Window(
        grad=jax.tree.map(jnp.add, state.window.grad, g),
        cost_sum=state.window.cost_sum + cost,
        count=state.window.count + 1.0,
    )
    new_state, meta = _maybe_meta_update(state, window, task_index, c)
    metrics = dict(
        cost_returns=traj.returns,
        finetune_returns=ft_returns,
        cost=cost,
        steps=jnp.sum(traj.lengths) + ft_steps,
        **meta,
    )
    return new_state, metrics


def _maybe_meta_update(state: PBLRLState, window: Window, task_index, c):
    """The meta step, applied where task_index + 1 is a multiple of N (a select, not a branch:
    N is traced, and the step costs O(d))."""
    is_meta = meta_period_done(task_index, c.N)
    n = window.count
    mean_cost = window.cost_sum / jnp.maximum(n, 1.0)
    scale = 1.0 / jnp.maximum(n, 1.0) if c.grad_reduction == "mean" else 1.0
    g_cost = jax.tree.map(lambda x: x * scale, window.grad)

    def regulariser(d):
        return bounds.sqrt_regularizer(kl(d, state.prior), c.N, c.delta)

    g_reg = jax.grad(regulariser)(state.dist)
    grad = jax.tree.map(jnp.add, g_cost, g_reg)
    opt = make_optimizer(c.meta_optimizer)
    direction, opt_state = opt.update(grad, state.opt_state, state.dist)
    dist = jax.tree.map(lambda p, u: p - c.beta * u, state.dist, direction)
    prior = ema(state.prior, dist, c.lam)

    kl_div = kl(state.dist, state.prior)
    meta = dict(
        is_meta=is_meta,
        window_cost=mean_cost,
        kl=kl_div,
        bound_sqrt=bounds.sqrt_bound(mean_cost, kl_div, c.N, c.delta),
        bound_klinv=bounds.kl_inverse_bound(mean_cost, kl_div, c.N, c.delta),
    )
    meta = {k: (v if k == "is_meta" else jnp.where(is_meta, v, jnp.nan)) for k, v in meta.items()}

    empty = Window(grad=_zeros_like_dist(state.dist), cost_sum=jnp.float32(0.0),
                   count=jnp.float32(0.0))
    last = LastWindow(dist=state.dist, prior=state.prior, cost=mean_cost, n=n)
    updated = PBLRLState(dist=dist, prior=prior, opt_state=opt_state, window=empty,
                         last_window=last)
    kept = state.replace(window=window)
    new_state = select(is_meta, updated, kept)
    return new_state, meta
