"""Normalised episode costs in [0, 1] and the score-function gradient of their mean.

Theorem 2 of the paper holds for costs in [0, 1]. Every task family declares bounds (lo, hi) on
an episode's return and the cost of an episode is clip((hi - G) / (hi - lo), 0, 1).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from pblrl_jax.rollout import Trajectory
from pblrl_jax.vpg import leave_one_out_mean, reward_to_go


def episode_costs(returns: jax.Array, bounds: tuple[float, float]) -> jax.Array:
    """f32[E] costs clip((hi - G) / (hi - lo), 0, 1) for f32[E] returns G."""
    lo, hi = bounds
    return jnp.clip((hi - returns) / (hi - lo), 0.0, 1.0)


def cost_weights(traj: Trajectory, bounds: tuple[float, float]) -> jax.Array:
    """Per-step weights f32[H, E] whose score-function surrogate has gradient d(mean cost)/d theta.

    mean cost = mean_e (hi - G_e) / (hi - lo), so its gradient is -1 / (hi - lo) times the
    gradient of the mean return. We use the undiscounted reward-to-go (the cost is undiscounted)
    minus the leave-one-out mean of the other episodes at the same step, which keeps the
    estimate unbiased. Episodes whose return lies outside [lo, hi] have a clipped, constant cost
    and get weight 0.
    """
    lo, hi = bounds
    rtg = reward_to_go(traj.rewards, jnp.float32(1.0))
    adv = (rtg - leave_one_out_mean(rtg)) * traj.mask
    g = traj.returns
    inside = ((g >= lo) & (g <= hi)).astype(jnp.float32)
    return -adv * inside[None, :] / (hi - lo)
