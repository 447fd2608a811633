"""Any gymnax environment as a lifelong task family, from a config alone.

    env: gymnax/Pendulum-v1
    env_kwargs:
      task: {g: {normal: [10.0, 1.0], min: 5.0}, m: {uniform: [0.5, 1.5]}}
      reward_range: [-16.3, 0.0]      # optional where the env's range is known (below)

Each task draws the named `EnvParams` fields of the environment, independently; every other
field keeps gymnax's default (`max_steps_in_episode` is the run's horizon). A field's
distribution is one of

    {normal: [mean, std]}   {uniform: [low, high]}   {choice: [v1, v2, ...]}  (equal odds)

with optional `min` / `max` that clip the draw. Integer fields (e.g. MinAtar's intervals) round
the draw to the nearest integer. The recorded task parameter (`task_param`) is the first
sampled field in sorted order.

Costs: the cost of an episode is exact in [0, 1] by construction, as for every family: each
step's reward is clipped into the per-step `reward_range` (pblrl_jax.core.costs), and the return
bounds follow from it. Where `reward_range` is not given it is taken from the environment where
it is known (`KNOWN_RANGES`: then nothing is ever clipped), and is required otherwise.
Observations are flattened to a vector (MinAtar's 10 x 10 x C images become 100 C inputs).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Optional

import jax
import jax.numpy as jnp
from gymnax.environments import environment, spaces

from envs import scalar_distribution
from envs.family import TaskFamily, clipped_return_bounds, invalid, is_number, thaw

PREFIX = "gymnax/"
# Environments whose step_env ignores its key (no step keys drawn then).
DETERMINISTIC = ("Pendulum-v1", "CartPole-v1", "MountainCar-v0", "MountainCarContinuous-v0")


def _pendulum_range(params, ranges) -> tuple[float, float]:
    """Pendulum's reward -(theta^2 + 0.1 theta_dot^2 + 0.001 u^2) with |theta| <= pi,
    |theta_dot| <= max_speed, |u| <= max_torque: the largest values the task can draw."""
    speed = max(_largest(params, ranges, "max_speed"), 1.0)  # reset draws |theta_dot| <= 1
    torque = _largest(params, ranges, "max_torque")
    return (-(math.pi ** 2 + 0.1 * speed ** 2 + 0.001 * torque ** 2), 0.0)


def _acrobot_range(params, ranges):
    # Acrobot-v1 in gymnax: -1 per step until the goal, 0 at it.
    return (-1.0, 0.0)


KNOWN_RANGES = {
    "Pendulum-v1": _pendulum_range,
    "Acrobot-v1": _acrobot_range,
    "MountainCar-v0": lambda p, s: (-1.0, 0.0),
    "CartPole-v1": lambda p, s: (0.0, 1.0),
}


def _largest(params, ranges, field: str) -> float:
    """The largest value `field` takes over the task distribution (its default if not drawn)."""
    if field not in ranges:
        return float(getattr(params, field))
    d = ranges[field]
    if "max" in d:
        return float(d["max"])
    if "uniform" in d:
        return float(d["uniform"][1])
    if "choice" in d:
        return float(max(d["choice"]))
    raise ValueError(f"{field}: a normal draw without `max` is unbounded, so the reward range "
                     f"is unknown: give {field} a `max`, or declare reward_range")


def _flat(obs: jax.Array) -> jax.Array:
    """f32[o]: an observation of any shape (MinAtar's [10, 10, C] bools) as a float vector."""
    return jnp.ravel(obs).astype(jnp.float32)


class FlatObsEnv(environment.Environment):
    """A gymnax env with flat float32 observations: the full gymnax API (its `reset` / `step`
    with auto-reset, spaces, `default_params`), plus the static traits `pblrl_jax.core.rollout` reads.

    The loop calls `reset_env` / `step_env` only. `reset` / `step` are the wrapped env's own
    (some override gymnax's, e.g. DeepSea keeps its episode tallies across auto-resets) with
    the observations flattened, so gymnax's wrappers (`FlattenObservationWrapper`,
    `LogWrapper`, ...) and gymnax-based trainers take the family's env as any gymnax env.
    """

    def __init__(self, env, stochastic: bool):
        super().__init__()
        self._env = env
        self.stochastic_step = stochastic
        self.never_terminates = False

    @property
    def default_params(self):
        """The wrapped env's defaults (gymnax's horizon; the family's tasks set their own)."""
        return self._env.default_params

    def reset_env(self, key: jax.Array, params):
        """(obs: f32[o], state) with the wrapped env's observation flattened."""
        obs, state = self._env.reset_env(key, params)
        return _flat(obs), state

    def step_env(self, key: jax.Array, state, action, params):
        """(obs: f32[o], state, reward: f32[], terminated: bool[], info), no auto-reset."""
        obs, state, reward, done, info = self._env.step_env(key, state, action, params)
        return _flat(obs), state, jnp.asarray(reward, jnp.float32), done, info

    @functools.partial(jax.jit, static_argnames=("self",))
    def reset(self, key: jax.Array, params=None):
        """gymnax's `reset`: (obs: f32[o], state); `params` None: `default_params`."""
        obs, state = self._env.reset(key, params)
        return _flat(obs), state

    @functools.partial(jax.jit, static_argnames=("self",))
    def step(self, key: jax.Array, state, action, params=None):
        """gymnax's `step` with auto-reset: (obs: f32[o], state, reward: f32[], terminated,
        truncated, info), `info["final_observation"]` flattened too."""
        obs, state, reward, terminated, truncated, info = self._env.step(key, state, action,
                                                                          params)
        info = {**info, "final_observation": _flat(info["final_observation"])}
        return (_flat(obs), state, jnp.asarray(reward, jnp.float32), terminated, truncated,
                info)

    def is_terminated(self, state, params) -> jax.Array:
        return self._env.is_terminated(state, params)

    def is_truncated(self, state, params) -> jax.Array:
        return self._env.is_truncated(state, params)

    def action_space(self, params=None):
        return self._env.action_space(params)

    def observation_space(self, params) -> spaces.Box:
        """The wrapped env's observation space as the Box of f32[o] that `reset_env` /
        `step_env` return: a Box flattened (its bounds broadcast to its shape first, so a
        scalar bound stays valid), a Discrete(n) as Box(0, n - 1, (1,)) (FrozenLake's index)."""
        space = self._env.observation_space(params)
        if isinstance(space, spaces.Discrete):
            return spaces.Box(jnp.zeros(1), jnp.full(1, space.n - 1.0), (1,), jnp.float32)
        shape = tuple(space.shape)

        def bound(v):
            return jnp.ravel(jnp.broadcast_to(jnp.asarray(v, jnp.float32), shape))

        return spaces.Box(bound(space.low), bound(space.high), (math.prod(shape),),
                          jnp.float32)

    def state_space(self, params):
        return self._env.state_space(params)

    @property
    def num_actions(self) -> int:
        return self._env.num_actions

    @property
    def name(self) -> str:
        return self._env.name


def env_ids() -> list[str]:
    import gymnax

    return list(gymnax.registered_envs)


def check_task(name: str, params, task: Optional[dict]) -> dict:
    """The task spec checked against the env's `EnvParams` fields; returns it normalised
    ({field: {dist: [floats], min?: float, max?: float}})."""
    if task is None:
        return {}
    if not isinstance(task, dict):
        invalid(name, "task", task,
                "a mapping {field: {normal|uniform|choice: [...], min, max}}")
    fields = {f.name: getattr(params, f.name) for f in dataclasses.fields(params)}
    sampleable = sorted(k for k, v in fields.items()
                        if k != "max_steps_in_episode" and jnp.ndim(v) == 0
                        and not isinstance(v, bool))
    out = {}
    for field, d in task.items():
        if field not in sampleable:
            invalid(name, f"task.{field}", d, f"a field of its EnvParams: {sampleable}"
                    + (" (max_steps_in_episode is the run's horizon)"
                       if field == "max_steps_in_episode" else ""))
        norm = scalar_distribution.check(name, f"task.{field}", d,
                                         "a mapping like {normal: [mean, std], min: 0.0}")
        out[str(field)] = norm
    return dict(sorted(out.items()))


def _draw(key, d: dict, like) -> jax.Array:
    v = scalar_distribution.draw(key, d)
    if jnp.issubdtype(jnp.asarray(like).dtype, jnp.integer):
        return jnp.round(v).astype(jnp.int32)
    return v


def gymnax_family(env_id: str, max_steps: int = 300, task: Optional[dict] = None,
                  reward_range: Optional[list] = None) -> TaskFamily:
    """The task family `gymnax/<env_id>`: `task` draws EnvParams fields per task (see the
    module doc); `reward_range` is the per-step reward range the cost clips into (default: the
    env's known range, `KNOWN_RANGES`)."""
    import gymnax

    name = PREFIX + env_id
    task, reward_range = thaw(task), thaw(reward_range)
    if env_id not in gymnax.registered_envs:
        raise ValueError(f"env={name!r} is invalid: allowed gymnax/<id> with id one of "
                         f"{sorted(gymnax.registered_envs)}")
    env, params = gymnax.make(env_id)
    ranges = check_task(name, params, task)
    if reward_range is None:
        if env_id not in KNOWN_RANGES:
            invalid(name, "reward_range", None, "[low, high], the per-step reward range "
                    f"(needed: {env_id}'s is not known here; known: {sorted(KNOWN_RANGES)})")
        try:
            rr = KNOWN_RANGES[env_id](params, ranges)
        except ValueError as e:
            raise ValueError(f"env {name!r}: task.{e}") from None
    else:
        if (not isinstance(reward_range, (list, tuple)) or len(reward_range) != 2
                or not all(map(is_number, reward_range)) or reward_range[1] <= reward_range[0]):
            invalid(name, "reward_range", reward_range, "[low, high] with low < high")
        rr = (float(reward_range[0]), float(reward_range[1]))
    base = params.replace(max_steps_in_episode=max_steps)
    fields = list(ranges)

    def sample_params(key: jax.Array):
        if not fields:
            return base
        keys = jax.random.split(key, len(fields))
        return base.replace(**{f: _draw(k, ranges[f], getattr(params, f))
                               for f, k in zip(fields, keys)})

    def task_param(p):
        return jnp.asarray(getattr(p, fields[0]) if fields else 0.0, jnp.float32)

    return TaskFamily(
        name=name, env=FlatObsEnv(env, stochastic=env_id not in DETERMINISTIC),
        sample_params=sample_params, task_param=task_param,
        return_bounds=clipped_return_bounds(max_steps, rr), max_steps=max_steps,
        kwargs={"task": ranges, "reward_range": None if reward_range is None else list(rr)},
        reward_range=rr,
    )
