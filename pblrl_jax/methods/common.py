"""What every method shares: its context and the initial policy distribution."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from pblrl_jax.distributions import DiagGaussian


@dataclasses.dataclass(frozen=True, eq=False)
class MethodContext:
    """Static context of a method: the config, the task family and the policy."""

    config: object
    family: object
    policy: object


def init_distribution(ctx: MethodContext, key: jax.Array) -> DiagGaussian:
    """The initial default policy P (the prior P0 starts equal to it).

    init:
      "flax": mu = flax's default initialisation of the MLP (LeCun-normal kernels, zero biases),
        std = init_std. Our default: a well-scaled network, so tanh units are not saturated.
      "authors": mu ~ U(-0.2, 0.2), std = init_std (the authors' code used 0.01).
      "paper": mu = 0, var = 1 (standard normal, as the paper states).
    """
    c = ctx.config
    d = ctx.policy.n_params
    if c.init == "flax":
        mu = ctx.policy.init_theta(key)
        log_var = jnp.full((d,), 2.0 * jnp.log(c.init_std), jnp.float32)
    elif c.init == "authors":
        mu = jax.random.uniform(key, (d,), jnp.float32, -0.2, 0.2)
        log_var = jnp.full((d,), 2.0 * jnp.log(c.init_std), jnp.float32)
    elif c.init == "paper":
        mu = jnp.zeros((d,), jnp.float32)
        log_var = jnp.zeros((d,), jnp.float32)
    else:
        raise ValueError(f"init={c.init!r}; allowed: 'flax', 'authors', 'paper'")
    return DiagGaussian(mu=mu, log_var=log_var)


def meta_period_done(task_index: jax.Array, n: jax.Array) -> jax.Array:
    """bool[]: task `task_index` (0-based) closes a window of N tasks."""
    n_int = jnp.maximum(jnp.round(n).astype(jnp.int32), 1)
    return jnp.mod(task_index + 1, n_int) == 0


def no_meta_metrics() -> dict:
    """The meta-update metrics of a task without a PAC-Bayes window (all NaN, is_meta False)."""
    nan = jnp.float32(jnp.nan)
    return dict(is_meta=jnp.bool_(False), window_cost=nan, kl=nan, bound_sqrt=nan,
                bound_klinv=nan)
