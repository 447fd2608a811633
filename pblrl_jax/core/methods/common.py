"""What every method shares: its context, the initial policy distribution, the meta-period test,
the fine-tuning call and the meta-update select."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from pblrl_jax.core import vpg
from pblrl_jax.core.distributions import DiagGaussian


@dataclasses.dataclass(frozen=True, eq=False)
class MethodContext:
    """What a method is built with: the task family and the policy (both static).

    The config is not here: it reaches `init` and `task_step` as an argument, a `Config` pytree
    whose traced fields (alpha, beta, lam, delta, N, gamma, and the traced fields of the method's
    own `cfg.options`, e.g. MAML's lr) are tracers inside the loop, so a method cannot read them
    as Python numbers by mistake.
    """

    family: object
    policy: object


def _init_flax(ctx, cfg, key):
    """mu = flax's default initialisation of the MLP (LeCun-normal kernels, zero biases),
    std = init_std. Our default: a well-scaled network, so tanh units are not saturated."""
    d = ctx.policy.n_params
    return ctx.policy.init_theta(key), jnp.full((d,), 2.0 * jnp.log(cfg.init_std), jnp.float32)


def _init_authors(ctx, cfg, key):
    """mu ~ U(-0.2, 0.2), std = init_std (the authors' code used 0.01)."""
    d = ctx.policy.n_params
    return (jax.random.uniform(key, (d,), jnp.float32, -0.2, 0.2),
            jnp.full((d,), 2.0 * jnp.log(cfg.init_std), jnp.float32))


def _init_paper(ctx, cfg, key):
    """mu = 0, var = 1 (standard normal, as the paper states)."""
    d = ctx.policy.n_params
    return jnp.zeros((d,), jnp.float32), jnp.zeros((d,), jnp.float32)


INITS = {"flax": _init_flax, "authors": _init_authors, "paper": _init_paper}


def init_distribution(ctx: MethodContext, cfg, key: jax.Array) -> DiagGaussian:
    """The initial default policy P (the prior P0 starts equal to it), by `cfg.init`."""
    mu, log_var = INITS[cfg.init](ctx, cfg, key)
    return DiagGaussian(mu=mu, log_var=log_var)


def meta_period_done(task_index: jax.Array, n: jax.Array) -> jax.Array:
    """bool[]: task `task_index` (0-based) closes a window of N tasks."""
    n_int = jnp.maximum(jnp.round(n).astype(jnp.int32), 1)
    return jnp.mod(task_index + 1, n_int) == 0


def finetune(ctx: MethodContext, cfg, key: jax.Array, theta: jax.Array, env_params,
             n_episodes: int):
    """`vpg.finetune` of theta on one task with the config's fine-tuning settings.

    Returns (theta_final: f32[d], returns: f32[n_episodes], steps: i32[]).
    """
    return vpg.finetune(
        key, theta, ctx.family.env, env_params, ctx.policy, n_episodes=n_episodes,
        episodes_per_update=cfg.episodes_per_update, horizon=cfg.horizon, alpha=cfg.alpha,
        gamma=cfg.gamma, optimizer=cfg.inner_optimizer, baseline=cfg.baseline,
    )


def select(pred: jax.Array, on_true, on_false):
    """Leafwise `where(pred, on_true, on_false)`: a meta update as a select, not a branch (N is
    traced, and the update costs O(d))."""
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


def no_meta_metrics() -> dict:
    """The meta-update metrics of a task without a PAC-Bayes window (all NaN, is_meta False)."""
    nan = jnp.float32(jnp.nan)
    return dict(is_meta=jnp.bool_(False), window_cost=nan, kl=nan, bound_sqrt=nan,
                bound_klinv=nan)
