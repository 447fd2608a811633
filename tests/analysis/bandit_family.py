"""`test-bandit`, a task family registered for tests only, whose expected cost is known exactly.

A task is a two-armed Bernoulli bandit played for one step: x ~ U(-1, 1), arm 0 pays 1 with
probability m + w x, arm 1 with probability m - w x (m, w task arguments, w <= min(m, 1 - m)).
The observation is the constant 1, so a policy theta plays arm 0 with a probability pi(theta)
that is the same on every task, and an episode's cost is 1 - reward in {0, 1} (return bounds
(0, 1), exact: nothing is clipped unless `reward_cap` < 1 declares a clipping range). Hence

    C(theta; x) = 1 - m - w x (2 pi(theta) - 1),    C_D(Q) = 1 - m   for every Q,

because E[x] = 0. What a distribution learns from a window is the arm its tasks favoured: its
cost on those tasks falls below 1 - m while its expected cost on a new task stays 1 - m, which
is what PAC-Bayes's "simultaneously for every Q" has to cover. With w = 0 every task costs
1 - m to every theta, so a sample of n tasks has C_S = 1 - m too (the sample step's truth).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct
from gymnax.environments import environment, spaces

from envs import registry
from envs.family import TaskFamily, check_number

NAME = "test-bandit"


@struct.dataclass
class EnvParams(environment.EnvParams):
    p0: float = 0.5  # arm 0's probability of paying 1
    p1: float = 0.5
    x: float = 0.0  # the task parameter
    max_steps_in_episode: int = 1


@struct.dataclass
class EnvState(environment.EnvState):
    time: int = 0


class Bandit(environment.Environment):
    """One pull of a two-armed Bernoulli bandit; observation the constant 1."""

    stochastic_step = True  # the reward is drawn from the step's key
    never_terminates = True  # episodes are exactly the horizon (1 step): `terminated` unread

    @property
    def default_params(self) -> EnvParams:
        return EnvParams()

    def reset_env(self, key, params):
        return jnp.ones((1,), jnp.float32), EnvState(time=0)

    def step_env(self, key, state, action, params):
        p = jnp.where(action == 0, params.p0, params.p1)
        reward = jax.random.bernoulli(key, p).astype(jnp.float32)
        return (jnp.ones((1,), jnp.float32), EnvState(time=state.time + 1), reward,
                jnp.bool_(True), {})

    def observation_space(self, params):
        return spaces.Box(0.0, 1.0, (1,), jnp.float32)

    def action_space(self, params):
        return spaces.Discrete(2)

    @property
    def num_actions(self) -> int:
        return 2


def bandit(max_steps: int = 1, m: float = 0.5, w: float = 0.4,
           reward_cap: float = 1.0) -> TaskFamily:
    """The family at horizon `max_steps` (1: one pull per episode; more pulls are more steps
    of the same task, and the return bounds (0, max_steps) stay exact). `reward_cap` < 1
    declares the per-step `reward_range` (0, reward_cap): the cost then clips every paying pull
    to reward_cap (a clipped family, for the statements' wording)."""
    m = check_number(NAME, "m", m, minimum=0.0)
    w = check_number(NAME, "w", w, minimum=0.0)
    cap = check_number(NAME, "reward_cap", reward_cap, minimum=0.0, strict=True)
    if not (m <= 1 and w <= min(m, 1 - m)):
        raise ValueError(f"env {NAME!r}: need 0 <= w <= min(m, 1 - m), got m={m}, w={w}")

    def sample_params(key):
        x = jax.random.uniform(key, minval=-1.0, maxval=1.0)
        return EnvParams(p0=m + w * x, p1=m - w * x, x=x, max_steps_in_episode=max_steps)

    clip = cap < 1.0
    return TaskFamily(name=NAME, env=Bandit(), sample_params=sample_params,
                      task_param=lambda p: p.x,
                      return_bounds=(0.0, float(max_steps) * (cap if clip else 1.0)),
                      max_steps=max_steps, kwargs={"m": m, "w": w, "reward_cap": cap},
                      reward_range=(0.0, cap) if clip else None,
                      # One span task per call: the span program compiles in half the time
                      # (one-step episodes leave nothing to vectorise across tasks).
                      span_batch=(1, True))


def expected_cost(m: float) -> float:
    """C_D(Q) of every distribution Q over policies, for one-pull episodes (no reward_cap)."""
    return 1.0 - m


def register() -> None:
    """Adds `test-bandit` to the registry (idempotent)."""
    registry.register_family(NAME, bandit, overwrite=True)
