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
      stochastic_step, never_terminates: the env's static traits (properties, read from `env`;
        see `pblrl_jax.rollout.rollout`).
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

    @property
    def stochastic_step(self) -> bool:
        """Whether `env.step_env` uses its PRNG key (CartPole's and Swimmer's do not)."""
        return env_traits(self.env)[0]

    @property
    def never_terminates(self) -> bool:
        """Whether `env.step_env`'s `terminated` is always False (Swimmer-Vel's is)."""
        return env_traits(self.env)[1]


def env_traits(env) -> tuple[bool, bool]:
    """(stochastic_step, never_terminates) of a gymnax env; the safe (True, False) if undeclared."""
    return bool(getattr(env, "stochastic_step", True)), bool(getattr(env, "never_terminates", False))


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
        action_dim=2, max_steps=max_steps, kwargs={"s": s, "mean": mean},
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
        kwargs={"mean": mean, "std": std, "min_mass": min_mass},
    )


_SWIMMER_ENVS: dict = {}

# Swimmer-Vel's return bounds: per step r = -1.5 |v_x - v_goal| - 1e-4 ||a||^2 lies in
# [-1.5 (|v_x| + v_max) - 2e-4, 0]; v_x oscillates within a stroke (|v_x| up to ~2.8 m/s), but its
# mean over an episode stays small. Measured over 300-step episodes (RK4, v_goal = 0.15, see
# docs/SWIMMER.md): mean |v_x - v_goal| per step is 0.25-0.34 at most for flax-initialised policies
# (0.77 with their weights x5), 0.48 for uniform random actions, 0.62-0.93 for full-amplitude
# sinusoidal strokes. lo = -max_steps * 1.5 * (v_max + SWIMMER_V_MARGIN) with a 0.6 m/s margin
# (-1.2 per step at v_max = 0.2) holds every measured episode but the full-stroke ones; those
# (and anything worse) clip to cost 1.
SWIMMER_V_MARGIN = 0.6


def _swimmer_vel(
    max_steps: int = 300, v_min: float = 0.1, v_max: float = 0.2, integrator: str = "rk4"
) -> TaskFamily:
    from envs import swimmer  # MuJoCo/MJX are imported only when Swimmer-Vel is used.

    _positive("swimmer-vel", "v_min", v_min, allow_zero=True)
    _positive("swimmer-vel", "v_max", v_max, allow_zero=True)
    if v_max < v_min:
        raise ValueError(f"env 'swimmer-vel': v_max={v_max!r} must be >= v_min={v_min!r}")
    if integrator not in swimmer.INTEGRATORS:
        raise ValueError(
            f"env 'swimmer-vel': integrator={integrator!r}; allowed: {sorted(swimmer.INTEGRATORS)}"
        )
    # One env (one MJX model) per integrator, so every family shares the jit caches.
    if integrator not in _SWIMMER_ENVS:
        _SWIMMER_ENVS[integrator] = swimmer.SwimmerVel(integrator)
    env = _SWIMMER_ENVS[integrator]
    base = env.default_params.replace(max_steps_in_episode=max_steps)

    def sample_params(key: jax.Array) -> swimmer.EnvParams:
        return base.replace(v_goal=jax.random.uniform(key, (), jnp.float32, v_min, v_max))

    per_step = swimmer.VEL_WEIGHT * (max(abs(v_min), abs(v_max)) + SWIMMER_V_MARGIN)
    return TaskFamily(
        name="swimmer-vel", env=env, sample_params=sample_params,
        task_param=lambda p: jnp.asarray(p.v_goal, jnp.float32),
        return_bounds=(-float(max_steps) * per_step, 0.0), obs_dim=8,
        action_kind="continuous", action_dim=2, max_steps=max_steps,
        kwargs={"v_min": v_min, "v_max": v_max, "integrator": integrator},
    )


_LUNAR_ENVS: dict = {}

# LunarLander return bounds (gymnasium's reward). An episode's return telescopes to
# shaping_{T-1} - shaping_0 - fuel +-100: shaping_0 is about -140 to -250 at reset, shaping <= 20,
# fuel <= 0.3 per step. The heuristic on Box2D scores 85-320 (docs/LUNARLANDER.md), random
# policies about -100 to -400. Declared (lo, hi) = (-400, 320): returns outside clip the cost.
LUNAR_BOUNDS = (-400.0, 320.0)


def _lunar_env(reward_mode: int):
    from envs import lunarlander

    if reward_mode not in _LUNAR_ENVS:
        _LUNAR_ENVS[reward_mode] = lunarlander.LunarLander(reward_mode=reward_mode)
    return _LUNAR_ENVS[reward_mode]


def _lunarlander(max_steps: int = 300) -> TaskFamily:
    env = _lunar_env(0)
    base = env.default_params.replace(max_steps_in_episode=max_steps)
    return TaskFamily(
        name="lunarlander", env=env, sample_params=lambda key: base,
        task_param=lambda p: jnp.asarray(p.x_goal, jnp.float32),
        return_bounds=LUNAR_BOUNDS, obs_dim=8, action_kind="discrete", action_dim=4,
        max_steps=max_steps, kwargs={},
    )


def _lunarlander_goal(
    max_steps: int = 300, goal_low: float = -1.0, goal_high: float = 1.0, reward: str = "sparse"
) -> TaskFamily:
    """LunarLander-Goal: x_goal ~ U(goal_low, goal_high) in observation units.

    reward="sparse" (the authors'): 0 per step, -100 when |x| >= 1, 100 exp(-|x - x_goal|) when the
    episode ends by crash or rest; bounds (-100, 100). reward="dense": gymnasium's reward with the
    shaping measured to (x_goal, 0); bounds as LunarLander's.
    """
    for k, v in (("goal_low", goal_low), ("goal_high", goal_high)):
        if not (isinstance(v, (int, float)) and math.isfinite(v)):
            raise ValueError(f"env 'lunarlander-goal': {k}={v!r} must be a finite number")
    if goal_high < goal_low:
        raise ValueError(
            f"env 'lunarlander-goal': goal_high={goal_high!r} must be >= goal_low={goal_low!r}"
        )
    modes = {"sparse": 1, "dense": 2}
    if reward not in modes:
        raise ValueError(f"env 'lunarlander-goal': reward={reward!r}; allowed: {sorted(modes)}")
    env = _lunar_env(modes[reward])
    base = env.default_params.replace(max_steps_in_episode=max_steps)

    def sample_params(key: jax.Array):
        return base.replace(
            x_goal=jax.random.uniform(key, (), jnp.float32, goal_low, goal_high)
        )

    bounds = (-100.0, 100.0) if reward == "sparse" else LUNAR_BOUNDS
    return TaskFamily(
        name="lunarlander-goal", env=env, sample_params=sample_params,
        task_param=lambda p: jnp.asarray(p.x_goal, jnp.float32),
        return_bounds=bounds, obs_dim=8, action_kind="discrete", action_dim=4,
        max_steps=max_steps,
        kwargs={"goal_low": goal_low, "goal_high": goal_high, "reward": reward},
    )


_FACTORIES: dict[str, tuple[Callable[..., TaskFamily], dict]] = {
    "cartpole-goal": (_cartpole_goal, {"s": 0.1, "mean": 0.0}),
    "cartpole-mass": (_cartpole_mass, {"mean": 1.0, "std": 0.5, "min_mass": 0.1}),
    "swimmer-vel": (_swimmer_vel, {"v_min": 0.1, "v_max": 0.2, "integrator": "rk4"}),
    "lunarlander": (_lunarlander, {}),
    "lunarlander-goal": (
        _lunarlander_goal, {"goal_low": -1.0, "goal_high": 1.0, "reward": "sparse"}
    ),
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
