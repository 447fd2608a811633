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
from pblrl_jax.costs import cost_weights, episode_costs
from pblrl_jax.distributions import DiagGaussian, ema, kl, reparameterize
from pblrl_jax.methods.common import MethodContext, init_distribution, meta_period_done
from pblrl_jax.rollout import rollout
from pblrl_jax.vpg import finetune, make_optimizer, surrogate_grad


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


def init(ctx: MethodContext, key: jax.Array) -> PBLRLState:
    dist = init_distribution(ctx, key)
    opt = make_optimizer(ctx.config.meta_optimizer)
    return PBLRLState(
        dist=dist, prior=dist, opt_state=opt.init(dist),
        window=Window(grad=_zeros_like_dist(dist), cost_sum=jnp.float32(0.0), count=jnp.float32(0.0)),
        last_window=LastWindow(dist=dist, prior=dist, cost=jnp.float32(0.0), n=jnp.float32(0.0)),
    )


def task_step(ctx: MethodContext, state: PBLRLState, key, env_params, task_index, hyper):
    c = ctx.config
    fam, policy = ctx.family, ctx.policy
    k_eps, k_cost, k_ft = jax.random.split(key, 3)

    eps = jax.random.normal(k_eps, state.dist.mu.shape)
    theta = reparameterize(state.dist, eps)
    traj = rollout(k_cost, theta, fam.env, env_params, policy, c.cost_episodes, c.horizon)
    cost = jnp.mean(episode_costs(traj.returns, fam.return_bounds))
    w = cost_weights(traj, fam.return_bounds)
    g_theta = surrogate_grad(theta, traj, w, policy)
    # Chain rule through theta = mu + exp(log_var / 2) * eps.
    g = DiagGaussian(mu=g_theta, log_var=g_theta * eps * state.dist.std * 0.5)

    _, ft_returns, ft_steps = finetune(
        k_ft, theta, fam.env, env_params, policy, n_episodes=c.finetune_episodes,
        episodes_per_update=c.episodes_per_update, horizon=c.horizon, alpha=hyper.alpha,
        gamma=hyper.gamma, optimizer=c.inner_optimizer, baseline=c.baseline,
    )

    window = Window(
        grad=jax.tree.map(jnp.add, state.window.grad, g),
        cost_sum=state.window.cost_sum + cost,
        count=state.window.count + 1.0,
    )
    new_state, meta = _maybe_meta_update(ctx, state, window, task_index, hyper)
    metrics = dict(
        cost_returns=traj.returns,
        finetune_returns=ft_returns,
        cost=cost,
        steps=jnp.sum(traj.lengths) + ft_steps,
        **meta,
    )
    return new_state, metrics


def _maybe_meta_update(ctx, state: PBLRLState, window: Window, task_index, hyper):
    """The meta step, applied where task_index + 1 is a multiple of N (a select, not a branch:
    N is traced, and the step costs O(d))."""
    c = ctx.config
    is_meta = meta_period_done(task_index, hyper.n)
    n = window.count
    mean_cost = window.cost_sum / jnp.maximum(n, 1.0)
    scale = 1.0 / jnp.maximum(n, 1.0) if c.grad_reduction == "mean" else 1.0
    g_cost = jax.tree.map(lambda x: x * scale, window.grad)

    def regulariser(d):
        return bounds.sqrt_regularizer(kl(d, state.prior), hyper.n, hyper.delta)

    g_reg = jax.grad(regulariser)(state.dist)
    grad = jax.tree.map(jnp.add, g_cost, g_reg)
    opt = make_optimizer(c.meta_optimizer)
    direction, opt_state = opt.update(grad, state.opt_state, state.dist)
    dist = jax.tree.map(lambda p, u: p - hyper.beta * u, state.dist, direction)
    prior = ema(state.prior, dist, hyper.lam)

    kl_div = kl(state.dist, state.prior)
    meta = dict(
        is_meta=is_meta,
        window_cost=mean_cost,
        kl=kl_div,
        bound_sqrt=bounds.sqrt_bound(mean_cost, kl_div, hyper.n, hyper.delta),
        bound_klinv=bounds.kl_inverse_bound(mean_cost, kl_div, hyper.n, hyper.delta),
    )
    meta = {k: (v if k == "is_meta" else jnp.where(is_meta, v, jnp.nan)) for k, v in meta.items()}

    empty = Window(grad=_zeros_like_dist(state.dist), cost_sum=jnp.float32(0.0),
                   count=jnp.float32(0.0))
    last = LastWindow(dist=state.dist, prior=state.prior, cost=mean_cost, n=n)
    updated = PBLRLState(dist=dist, prior=prior, opt_state=opt_state, window=empty,
                         last_window=last)
    kept = state.replace(window=window)
    new_state = jax.tree.map(lambda a, b: jnp.where(is_meta, a, b), updated, kept)
    return new_state, meta
