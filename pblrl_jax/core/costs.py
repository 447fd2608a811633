"""Normalised episode costs in [0, 1] and the score-function gradient of their mean.

Theorem 2 of the paper holds for costs in [0, 1]. A task family makes its costs lie there in
one of two ways (envs/family.py):

- exact return bounds (lo, hi), derived from the reward (CartPole: (0, H); sparse
  LunarLander-Goal: (-100, 100)): the cost of an episode is (hi - G) / (hi - lo);
- a declared per-step reward range (`reward_range`, and `final_reward_range` for an episode's
  last step, where terminal bonuses fall) where no return bound can be derived (Swimmer-Vel,
  dense LunarLander-Goal): each step's reward is clipped into its range *inside the cost*, so the
  clipped return G_c lies in the bounds derived from the ranges and the cost
  (hi - G_c) / (hi - lo) is in [0, 1] by construction, with no episode-level clipping.

Either way the final `clip(., 0, 1)` changes nothing (tests/test_costs.py drives every family
with adversarial actions to check it); it only guards against float rounding. The gradient
(`cost_weights`) is the score-function gradient of that same cost: the reward-to-go of the
clipped rewards.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from pblrl_jax.core.rollout import Trajectory
from pblrl_jax.core.vpg import leave_one_out_mean, reward_to_go


def episode_costs(returns: jax.Array, bounds: tuple[float, float]) -> jax.Array:
    """f32[E] costs clip((hi - G) / (hi - lo), 0, 1) for f32[E] returns G."""
    lo, hi = bounds
    return jnp.clip((hi - returns) / (hi - lo), 0.0, 1.0)


def _last_step(mask: jax.Array) -> jax.Array:
    """bool[H, E]: the last step of each episode."""
    following = jnp.concatenate([mask[1:], jnp.zeros_like(mask[:1])], axis=0)
    return mask & ~following


def cost_rewards(traj: Trajectory, family) -> jax.Array:
    """f32[H, E]: the rewards the cost is made of (clipped into the family's declared per-step
    ranges where it declares them; the env's rewards otherwise)."""
    if getattr(family, "reward_range", None) is None:
        return traj.rewards
    lo, hi = family.reward_range
    f_lo, f_hi = family.final_reward_range or family.reward_range
    last = _last_step(traj.mask)
    clipped = jnp.clip(traj.rewards, jnp.where(last, f_lo, lo), jnp.where(last, f_hi, hi))
    return jnp.where(traj.mask, clipped, 0.0)


def clipped_fraction(traj: Trajectory, family) -> jax.Array:
    """f32[]: the fraction of the episodes' steps whose reward the cost clipped (0 for families
    with exact return bounds)."""
    changed = (cost_rewards(traj, family) != traj.rewards) & traj.mask
    return jnp.sum(changed) / jnp.maximum(jnp.sum(traj.mask), 1)


def trajectory_costs(traj: Trajectory, family) -> jax.Array:
    """f32[E]: each episode's normalised cost in [0, 1]."""
    return episode_costs(jnp.sum(cost_rewards(traj, family), axis=0), family.return_bounds)


def cost_weights(traj: Trajectory, family) -> jax.Array:
    """Per-step weights f32[H, E] whose score-function surrogate has gradient d(mean cost)/d theta.

    mean cost = mean_e (hi - G_e) / (hi - lo) with G_e the episode's (clipped) cost return, so
    its gradient is -1 / (hi - lo) times the gradient of the mean of G_e. Each clipped reward is a
    function of its step's transition, so the score-function estimate with the clipped rewards'
    undiscounted reward-to-go is unbiased for it; the leave-one-out mean of the other episodes at
    the same step is the baseline (unbiased too).
    """
    lo, hi = family.return_bounds
    rtg = reward_to_go(cost_rewards(traj, family), jnp.float32(1.0))
    adv = (rtg - leave_one_out_mean(rtg)) * traj.mask
    return -adv / (hi - lo)
