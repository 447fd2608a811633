"""`TaskFamily`: a distribution over tasks of one gymnax environment, and the checks that every
family's factory uses on its arguments.

A family module (`envs/cartpole.py`, ...) holds its env, its task sampler, its return bounds and
its defaults, the defaults written once, in the factory's signature
(`def cartpole_goal(max_steps=300, s=0.1, mean=0.0) -> TaskFamily`). `envs.registry` maps names
to those factories.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, Optional, Sequence

import jax


@dataclasses.dataclass(frozen=True)
class BenchHints:
    """What `pblrl bench` measures a family with, declared by the family (its cost per step
    is the family's to know).

    Attributes:
      reference: (library, environment id) the bare env step is compared with: ("gymnax", id)
        is stepped in the same vmapped scan as ours, ("gymnasium", id) one env from a Python
        loop; None: no reference.
      sizes: (key, value) pairs that replace bench's base sizes for this family (env_batch,
        env_steps, reps, gym_steps, seeds, tasks): a slow family's smaller batches.
      task_seconds: (seeds, seconds) the family's target for the loop's seconds per task at
        that seed count, which bench marks met or missed; None: no target.
    """

    reference: Optional[tuple[str, str]] = None
    sizes: tuple = ()
    task_seconds: Optional[tuple[int, float]] = None


@dataclasses.dataclass(frozen=True, eq=False)
class TaskFamily:
    """A distribution over tasks of one gymnax environment.

    Attributes:
      name: registry name.
      env: a `gymnax.environments.environment.Environment`: the loop uses its `reset_env` /
        `step_env` (no auto-reset); gymnax's `reset` / `step` (auto-reset), `action_space`,
        `observation_space` and `default_params` make it usable by gymnax's wrappers and
        gymnax-based trainers. It declares the static traits `stochastic_step` and
        `never_terminates` (read by `pblrl_jax.core.rollout.rollout`).
      sample_params: `key -> EnvParams`, one task drawn from the task distribution.
      task_param: `EnvParams -> f32[]`, the scalar that identifies a task (for metrics).
      return_bounds: (lo, hi) of one episode's (cost) return at the configured horizon; the cost
        of an episode is (hi - G) / (hi - lo), in [0, 1] by construction (`pblrl_jax.core.costs`).
        Exact bounds derived from the reward where no `reward_range` is declared; else derived
        from the ranges (`clipped_return_bounds`).
      max_steps: the horizon the bounds were declared for.
      kwargs: the task arguments, defaults filled in (for the record).
      obs_dim: observation size; action_kind: "discrete" or "continuous"; action_dim: number of
        actions (discrete) or action size (continuous). Read off the env's gymnax spaces
        (`io_from_spaces`) where not given, as the built-in families leave them.
      reward_range: (r_lo, r_hi) per-step range that the cost clips each reward into, for
        families whose return has no derivable bound; None where `return_bounds` are exact.
      final_reward_range: the range for an episode's last step (terminal bonuses), containing
        `reward_range`; None: the same as `reward_range`.
      bench: `BenchHints` for `pblrl bench` (reference, sizes, target).
      span_batch: (tasks per call, one seed per call on a CPU) of `pblrl certify`'s span
        evaluation, whose lanes each carry their own theta. Narrow calls suit an env that XLA
        steps (the lanes' weights stay in cache, LunarLander's contact sweeps are skipped more
        often); an env stepped on the host (Swimmer's MuJoCo C) pays per call instead.
        Measured on 2 cores, Fig 4's run, 50 span tasks x 10 seeds x L = 50: 117 s at 10 tasks
        x 5 seeds per call, 61 s at 2 x 5, 31 s at 2 x 1 (`benchmarks/certify_parts.py`).
    """

    name: str
    env: Any
    sample_params: Callable[[jax.Array], Any]
    task_param: Callable[[Any], jax.Array]
    return_bounds: tuple[float, float]
    max_steps: int
    kwargs: dict
    reward_range: Optional[tuple[float, float]] = None
    final_reward_range: Optional[tuple[float, float]] = None
    obs_dim: Optional[int] = None
    action_kind: Optional[str] = None
    action_dim: Optional[int] = None
    bench: BenchHints = BenchHints()
    span_batch: tuple[int, bool] = (2, True)

    def __post_init__(self):
        if None in (self.obs_dim, self.action_kind, self.action_dim):
            derived = io_from_spaces(self.env, self.default_params)
            for key, v in zip(("obs_dim", "action_kind", "action_dim"), derived):
                if getattr(self, key) is None:
                    object.__setattr__(self, key, v)

    @property
    def default_params(self) -> Any:
        """The env's default task at the family's horizon (`env.default_params` with
        `max_steps_in_episode = max_steps`): what `gymnax.make(id)` returns beside the env. A
        task of the family is `sample_params(key)`."""
        return self.env.default_params.replace(max_steps_in_episode=self.max_steps)

    @property
    def stochastic_step(self) -> bool:
        """Whether `env.step_env` uses its PRNG key (CartPole's and Swimmer's do not)."""
        return bool(self.env.stochastic_step)

    @property
    def never_terminates(self) -> bool:
        """Whether `env.step_env`'s `terminated` is always False (Swimmer-Vel's is)."""
        return bool(self.env.never_terminates)


def io_from_spaces(env, params) -> tuple[int, str, int]:
    """(obs_dim, action_kind, action_dim) of a gymnax env's spaces at `params`: the flattened
    observation size; "discrete" with the number of actions for a `Discrete` action space (one
    with `n`), else "continuous" with the flattened action size."""
    space = env.action_space(params)
    obs_dim = int(math.prod(env.observation_space(params).shape))
    if hasattr(space, "n"):
        return obs_dim, "discrete", int(space.n)
    return obs_dim, "continuous", int(math.prod(space.shape))


class FrozenMap(tuple):
    """A mapping frozen into sorted (key, value) pairs: hashable, so a nested task argument (a
    gymnax family's `task` spec) can sit in a `Config`'s static `env_kwargs`."""

    __slots__ = ()


def freeze(v: Any) -> Any:
    """dicts -> FrozenMap, lists -> tuples, recursively (hashable, order-independent)."""
    if isinstance(v, dict):
        return FrozenMap(sorted(((str(k), freeze(x)) for k, x in v.items()), key=lambda kv: kv[0]))
    if isinstance(v, (list, tuple)) and not isinstance(v, FrozenMap):
        return tuple(freeze(x) for x in v)
    return v


def thaw(v: Any) -> Any:
    """The inverse of `freeze`: FrozenMap -> dict, tuples -> lists (YAML- and JSON-friendly)."""
    if isinstance(v, FrozenMap):
        return {k: thaw(x) for k, x in v}
    if isinstance(v, (list, tuple)):
        return [thaw(x) for x in v]
    return v


def clipped_return_bounds(max_steps: int, reward_range: tuple[float, float],
                          final_reward_range: Optional[tuple[float, float]] = None
                          ) -> tuple[float, float]:
    """(lo, hi) that bound the return of any episode of at most `max_steps` steps whose rewards
    lie in `reward_range`, its last step's in `final_reward_range` (episodes may end early, so a
    range on one side of 0 contributes 0 on the other)."""
    r_lo, r_hi = reward_range
    f_lo, f_hi = final_reward_range or reward_range
    if not (f_lo <= r_lo <= r_hi <= f_hi):
        raise ValueError(f"final_reward_range {final_reward_range} must contain reward_range "
                         f"{reward_range}")
    lo = (max_steps - 1) * min(r_lo, 0.0) + min(f_lo, 0.0)
    hi = (max_steps - 1) * max(r_hi, 0.0) + max(f_hi, 0.0)
    return float(lo), float(hi)


def invalid(family: str, key: str, value: Any, allowed: str):
    """Raises the one-line ValueError every family check gives: the family, the argument, its
    value and what is allowed."""
    raise ValueError(f"env {family!r}: {key}={value!r} is invalid: allowed {allowed}")


def is_number(v: Any) -> bool:
    """A finite int or float, booleans refused (YAML reads `true` as one)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def check_number(family: str, key: str, value: Any, *, minimum: float | None = None,
                 strict: bool = False) -> float:
    """`value` as a float, or ValueError naming the family, the argument and what is allowed.

    Booleans and strings are refused (YAML reads `true` and `"0.1"` as such).
    """
    bound = "" if minimum is None else f" {'>' if strict else '>='} {minimum:g}"
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if ok and minimum is not None:
        ok = value > minimum if strict else value >= minimum
    if not ok:
        raise ValueError(f"env {family!r}: {key}={value!r} is invalid: allowed a finite "
                         f"number{bound}")
    return float(value)


def check_choice(family: str, key: str, value: Any, allowed: Sequence[str]) -> str:
    if value not in allowed:
        raise ValueError(f"env {family!r}: {key}={value!r} is invalid: allowed one of "
                         f"{sorted(allowed)}")
    return value


def check_order(family: str, low_key: str, low: float, high_key: str, high: float) -> None:
    if high < low:
        raise ValueError(f"env {family!r}: {high_key}={high!r} is invalid: allowed a number >= "
                         f"{low_key}={low!r}")
