"""Task-family registry: `make(name, **task_kwargs) -> TaskFamily`."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp

from envs import cartpole


@dataclasses.dataclass(frozen=True, eq=False)
class TaskFamily:
    """A distribution over tasks of one gymnax environment.

    Attributes:
      name: registry name.
      env: the gymnax environment (its `reset_env`/`step_env` are used without auto-reset).
      sample_params: `key -> EnvParams`, one task drawn from the task distribution.
      task_param: `EnvParams -> f32[]`, the scalar that identifies a task (for metrics).
      return_bounds: (lo, hi) of one episode's return at the configured horizon; the cost of an
        episode is clip((hi - G) / (hi - lo), 0, 1).
      obs_dim: observation size.
      action_kind: "discrete" or "continuous".
      action_dim: number of actions (discrete) or action size (continuous).
      max_steps: the horizon the bounds were declared for.
      kwargs: the task kwargs as given (for the record).
      stochastic_step: whether `env.step_env` uses its PRNG key (CartPole's does not).
    """

    name: str
    env: Any
    sample_params: Callable[[jax.Array], Any]
    task_param: Callable[[Any], jax.Array]
    return_bounds: tuple[float, float]
    obs_dim: int
    action_kind: str
    action_dim: int
    max_steps: int
    kwargs: dict
    stochastic_step: bool = True


def _check_kwargs(name: str, given: dict, allowed: dict) -> dict:
    unknown = sorted(set(given) - set(allowed))
    if unknown:
        raise ValueError(
            f"env {name!r}: unknown task argument(s) {unknown}; allowed: {sorted(allowed)}"
        )
    out = dict(allowed)
    out.update(given)
    return out


def _positive(name: str, key: str, value: float, allow_zero: bool = False) -> None:
    ok = value >= 0 if allow_zero else value > 0
    if not (isinstance(value, (int, float)) and math.isfinite(value) and ok):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"env {name!r}: {key}={value!r} must be a finite number {bound}")


def _cartpole_goal(max_steps: int = 300, s: float = 0.1, mean: float = 0.0) -> TaskFamily:
    _positive("cartpole-goal", "s", s, allow_zero=True)
    env = cartpole.CartPoleGoal()
    base = env.default_params.replace(max_steps_in_episode=max_steps)

    def sample_params(key: jax.Array) -> cartpole.EnvParams:
        return base.replace(x_goal=mean + s * jax.random.normal(key, ()))

    return TaskFamily(
        name="cartpole-goal", env=env, sample_params=sample_params,
        task_param=lambda p: jnp.asarray(p.x_goal, jnp.float32),
        return_bounds=(0.0, float(max_steps)), obs_dim=4, action_kind="discrete",
        action_dim=2, max_steps=max_steps, kwargs={"s": s, "mean": mean}, stochastic_step=False,
    )


def _cartpole_mass(
    max_steps: int = 300, mean: float = 1.0, std: float = 0.5, min_mass: float = 0.1
) -> TaskFamily:
    _positive("cartpole-mass", "mean", mean)
    _positive("cartpole-mass", "std", std, allow_zero=True)
    _positive("cartpole-mass", "min_mass", min_mass)
    env = cartpole.CartPoleMass()
    base = env.default_params.replace(max_steps_in_episode=max_steps)

    def sample_params(key: jax.Array) -> cartpole.EnvParams:
        m = jnp.maximum(mean + std * jax.random.normal(key, ()), min_mass)
        return cartpole.with_masscart(base, m)

    return TaskFamily(
        name="cartpole-mass", env=env, sample_params=sample_params,
        task_param=lambda p: jnp.asarray(p.masscart, jnp.float32),
        return_bounds=(0.0, float(max_steps)), obs_dim=4, action_kind="discrete",
        action_dim=2, max_steps=max_steps,
        kwargs={"mean": mean, "std": std, "min_mass": min_mass}, stochastic_step=False,
    )


_FACTORIES: dict[str, tuple[Callable[..., TaskFamily], dict]] = {
    "cartpole-goal": (_cartpole_goal, {"s": 0.1, "mean": 0.0}),
    "cartpole-mass": (_cartpole_mass, {"mean": 1.0, "std": 0.5, "min_mass": 0.1}),
}


def names() -> list[str]:
    """The registered task-family names."""
    return sorted(_FACTORIES)


def task_kwargs(name: str) -> dict:
    """The task arguments `name` accepts, with their defaults."""
    if name not in _FACTORIES:
        raise ValueError(f"unknown env {name!r}; known envs: {names()}")
    return dict(_FACTORIES[name][1])


def make(name: str, max_steps: int = 300, **task_kw: Any) -> TaskFamily:
    """Builds the task family `name`.

    Args:
      name: one of `names()`.
      max_steps: episode horizon; also sets the declared return bounds.
      **task_kw: task-distribution arguments (see `task_kwargs(name)`).
    """
    if name not in _FACTORIES:
        raise ValueError(f"unknown env {name!r}; known envs: {names()}")
    if not (isinstance(max_steps, int) and max_steps >= 1):
        raise ValueError(f"max_steps={max_steps!r} must be an integer >= 1")
    factory, allowed = _FACTORIES[name]
    kw = _check_kwargs(name, task_kw, allowed)
    return factory(max_steps=max_steps, **kw)
