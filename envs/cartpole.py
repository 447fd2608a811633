"""CartPole task families on top of gymnax's CartPole-v1.

Both families reuse gymnax's dynamics (`gymnax.environments.classic_control.cartpole`)
unchanged; they only add a task parameter to `EnvParams` and, for CartPole-Goal, replace the
reward. Observations are gymnax's (x, x_dot, theta, theta_dot): they never contain the task.

- CartPole-Goal: reward exp(-|x - x_goal|) per step (the paper prints exp|x - x_goal|, a sign
  slip; the authors' code uses the minus), x_goal ~ N(mean, s^2).
- CartPole-Mass: gymnasium's +1 per step; the cart mass m_c ~ N(mean, std^2), floored at
  `min_mass`. `total_mass` follows the sampled mass (`polemass_length` depends only on the pole).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct
from gymnax.environments.classic_control import cartpole as gx_cartpole

from envs.family import BenchHints, TaskFamily, check_number

# `pblrl bench`: gymnax's CartPole-v1 is the same physics, stepped in the same scan.
BENCH = BenchHints(reference=("gymnax", "CartPole-v1"))


@struct.dataclass
class EnvParams(gx_cartpole.EnvParams):
    """gymnax's CartPole parameters plus the goal position (0 for CartPole-Mass)."""

    x_goal: float = 0.0


EnvState = gx_cartpole.EnvState


def with_masscart(params: EnvParams, masscart: jax.Array) -> EnvParams:
    """Returns `params` with cart mass `masscart` and every quantity derived from it."""
    return params.replace(
        masscart=masscart,
        total_mass=masscart + params.masspole,
        polemass_length=params.masspole * params.length,
    )


class CartPoleGoal(gx_cartpole.CartPole):
    """gymnax CartPole whose reward is exp(-|x - x_goal|) on every step.

    The reward uses the cart position after the transition, as gymnasium's reward is computed
    on the new state.
    """

    # Static traits read by `pblrl_jax.core.rollout.rollout`: step_env ignores its key.
    stochastic_step = False
    never_terminates = False

    @property
    def default_params(self) -> EnvParams:
        return EnvParams()

    def step_env(self, key: jax.Array, state: EnvState, action: Any, params: EnvParams):
        prev_terminal = self.is_terminal(state, params)
        obs, new_state, _, done, info = super().step_env(key, state, action, params)
        reward = jnp.where(prev_terminal, 0.0, jnp.exp(-jnp.abs(new_state.x - params.x_goal)))
        return obs, new_state, reward, done, info

    @property
    def name(self) -> str:
        return "CartPole-Goal"


class CartPoleMass(gx_cartpole.CartPole):
    """gymnax CartPole (reward +1 per step) whose cart mass is a task parameter."""

    stochastic_step = False  # see CartPoleGoal
    never_terminates = False

    @property
    def default_params(self) -> EnvParams:
        return EnvParams()

    @property
    def name(self) -> str:
        return "CartPole-Mass"


def cartpole_goal(max_steps: int = 300, s: float = 0.1, mean: float = 0.0) -> TaskFamily:
    """CartPole-Goal: x_goal ~ N(mean, s^2). Return bounds (0, max_steps): the reward per step
    lies in (0, 1]."""
    s = check_number("cartpole-goal", "s", s, minimum=0.0)
    mean = check_number("cartpole-goal", "mean", mean)
    env = CartPoleGoal()
    base = env.default_params.replace(max_steps_in_episode=max_steps)

    def sample_params(key: jax.Array) -> EnvParams:
        return base.replace(x_goal=mean + s * jax.random.normal(key, ()))

    return TaskFamily(
        name="cartpole-goal", env=env, sample_params=sample_params,
        task_param=lambda p: jnp.asarray(p.x_goal, jnp.float32),
        return_bounds=(0.0, float(max_steps)), max_steps=max_steps,
        kwargs={"s": s, "mean": mean}, bench=BENCH,
    )


def cartpole_mass(max_steps: int = 300, mean: float = 1.0, std: float = 0.5,
                  min_mass: float = 0.1) -> TaskFamily:
    """CartPole-Mass: m_c = max(N(mean, std^2), min_mass). Return bounds (0, max_steps): +1 per
    step."""
    mean = check_number("cartpole-mass", "mean", mean, minimum=0.0, strict=True)
    std = check_number("cartpole-mass", "std", std, minimum=0.0)
    min_mass = check_number("cartpole-mass", "min_mass", min_mass, minimum=0.0, strict=True)
    env = CartPoleMass()
    base = env.default_params.replace(max_steps_in_episode=max_steps)

    def sample_params(key: jax.Array) -> EnvParams:
        m = jnp.maximum(mean + std * jax.random.normal(key, ()), min_mass)
        return with_masscart(base, m)

    return TaskFamily(
        name="cartpole-mass", env=env, sample_params=sample_params,
        task_param=lambda p: jnp.asarray(p.masscart, jnp.float32),
        return_bounds=(0.0, float(max_steps)), max_steps=max_steps,
        kwargs={"mean": mean, "std": std, "min_mass": min_mass}, bench=BENCH,
    )
