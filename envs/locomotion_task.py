"""A locomotion task declared in a config: what each task draws, the reward it defines from the
physics' quantities, and that reward's per-step range.

    task:   {velocity: {uniform: [0.0, 2.0]}}
    reward: {kind: target_velocity, ctrl_cost: 0.05, max_speed: 4.0}

Reward kinds, each with the task parameter it reads (drawn per task, never observed):

    target_velocity  velocity (scalar)      -weight |v_x - velocity|
    direction        direction (scalar)     weight direction v_x            (a signed 1-D direction)
                     or angle (radians)     weight (cos angle, sin angle) . (v_x, v_y)
    goal             goal (a point)         -weight ||(x, y) - goal||  (norm l1 or l2)

plus, for every kind, `- ctrl_cost |a|^2 - contact_cost sum(clip(cfrc_ext, contact_force_range)^2)
+ survive healthy`, where a is the clipped action, cfrc_ext MuJoCo's external (contact) forces
on every body after the step, and healthy = (the state is finite and the root's z lies in
`healthy_z`; always 1 without `healthy_z`); `terminate_when_unhealthy` ends the episode when it
is 0 (the survive bonus of that last step is then 0, as in gymnasium's Ant-v5). (v_x, v_y) is
the main body's horizontal velocity over the env step, (x, y) its position after it, both read
from `position`: "xpos", MuJoCo's `data.xpos` of the main body after the step (brax's `x.pos`,
gymnasium's Ant-v5), or "qpos", its root joint's coordinates in the new state (gymnasium's
HalfCheetah-v5).

Scalar task parameters take `{normal: [mean, std]}`, `{uniform: [low, high]}` or `{choice: [v1,
...]}`, with optional `min` / `max` clipping; `goal` takes `{disk: radius}` (uniform in the disk:
radius * sqrt(u), angle 2 pi u', as ProMP and PEARL draw it).

Costs: the per-step reward range is exact for the control, contact and survive terms (clipped
actions, clipped forces); the velocity and distance terms have no bound, so the cost clips each
step's reward into the range that `max_speed` (|v| beyond it is clipped) or `max_distance`
declares (DESIGN.md section 3), unless `reward_range` is given outright.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Optional

import jax
import jax.numpy as jnp
from flax import struct
from gymnax.environments import environment

from envs import scalar_distribution
from envs.family import invalid, is_number, thaw

KINDS = ("target_velocity", "direction", "goal")
TASK_KEYS = {"target_velocity": ("velocity",), "direction": ("direction", "angle"),
             "goal": ("goal",)}
POINT_DISTRIBUTIONS = ("disk",)
NORMS = ("l1", "l2")
POSITIONS = ("xpos", "qpos")


@struct.dataclass
class EnvParams(environment.EnvParams):
    """One task: the parameter its reward kind reads (the others keep their defaults).

    velocity: target forward velocity (m/s); direction: f32[2], the unit direction in the
    horizontal plane (a 1-D direction d is (d, 0)); goal: f32[2], the goal position (m)."""

    velocity: Any = 0.0
    direction: Any = struct.field(default_factory=lambda: jnp.array([1.0, 0.0], jnp.float32))
    goal: Any = struct.field(default_factory=lambda: jnp.zeros(2, jnp.float32))
    max_steps_in_episode: int = 1000


@dataclasses.dataclass(frozen=True)
class Reward:
    """A checked reward declaration (`check_reward`); hashable, so it can key an env cache."""

    kind: str
    weight: float = 1.0
    ctrl_cost: float = 0.0
    contact_cost: float = 0.0
    contact_force_range: tuple[float, float] = (-1.0, 1.0)
    survive: float = 0.0
    healthy_z: Optional[tuple[float, float]] = None
    terminate_when_unhealthy: bool = False
    max_speed: Optional[float] = None
    max_distance: Optional[float] = None
    norm: str = "l2"
    position: str = "xpos"

    def to_dict(self) -> dict:
        """The declaration as the config records it (plain values, defaults filled in)."""
        out = dataclasses.asdict(self)
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in out.items()}

    @property
    def needs_contact_forces(self) -> bool:
        return self.contact_cost != 0.0


@struct.dataclass
class Quantities:
    """What one env step measured, the reward's inputs (float32).

    velocity: f32[2] (v_x, v_y); position: f32[2] (x, y) after the step; ctrl: |a|^2 of the
    clipped action; contact: sum of the clipped cfrc_ext squared (0 where not computed);
    healthy: bool[]."""

    velocity: jax.Array
    position: jax.Array
    ctrl: jax.Array
    contact: jax.Array
    healthy: jax.Array


def _number(family, key, v, minimum=None, strict=False) -> float:
    ok = is_number(v) and (minimum is None or (v > minimum if strict else v >= minimum))
    if not ok:
        bound = "" if minimum is None else f" {'>' if strict else '>='} {minimum:g}"
        invalid(family, key, v, f"a finite number{bound}")
    return float(v)


def _range(family, key, v) -> tuple[float, float]:
    if (not isinstance(v, (list, tuple)) or len(v) != 2 or not all(map(is_number, v))
            or v[1] < v[0]):
        invalid(family, key, v, "[low, high], finite, low <= high")
    return float(v[0]), float(v[1])


REWARD_KEYS = tuple(f.name for f in dataclasses.fields(Reward))


def check_reward_range(family: str, v: Any) -> tuple[float, float]:
    """A declared per-step `reward_range` [low, high] with low < high."""
    if (not isinstance(v, (list, tuple)) or len(v) != 2 or not all(map(is_number, v))
            or v[1] <= v[0]):
        invalid(family, "reward_range", v, "[low, high], finite, low < high")
    return float(v[0]), float(v[1])


def check_reward(family: str, spec: Any) -> Reward:
    """The reward declaration `spec` (a mapping, see the module doc) checked and completed with
    `Reward`'s defaults; one-line ValueError naming the key."""
    merged = thaw(spec)
    if not isinstance(merged, dict):
        invalid(family, "reward", merged, f"a mapping with kind one of {list(KINDS)} and "
                                          f"optional keys {sorted(set(REWARD_KEYS) - {'kind'})}")
    unknown = sorted(set(merged) - set(REWARD_KEYS))
    if unknown:
        invalid(family, f"reward.{unknown[0]}", merged[unknown[0]],
                f"one of the keys {sorted(REWARD_KEYS)}")
    kind = merged.get("kind")
    if kind not in KINDS:
        invalid(family, "reward.kind", kind, f"one of {list(KINDS)}")
    out: dict = {"kind": kind}
    for key in ("weight", "ctrl_cost", "contact_cost", "survive"):
        if key in merged:
            out[key] = _number(family, f"reward.{key}", merged[key], minimum=0.0)
    for key in ("max_speed", "max_distance"):
        if merged.get(key) is not None:
            out[key] = _number(family, f"reward.{key}", merged[key], minimum=0.0, strict=True)
    if "contact_force_range" in merged:
        out["contact_force_range"] = _range(family, "reward.contact_force_range",
                                            merged["contact_force_range"])
    if merged.get("healthy_z") is not None:
        out["healthy_z"] = _range(family, "reward.healthy_z", merged["healthy_z"])
    if "terminate_when_unhealthy" in merged:
        v = merged["terminate_when_unhealthy"]
        if not isinstance(v, bool):
            invalid(family, "reward.terminate_when_unhealthy", v, "true or false")
        out["terminate_when_unhealthy"] = v
    for key, allowed in (("norm", NORMS), ("position", POSITIONS)):
        if key in merged and merged[key] not in allowed:
            invalid(family, f"reward.{key}", merged[key], f"one of {list(allowed)}")
        if key in merged:
            out[key] = merged[key]
    r = Reward(**out)
    if r.terminate_when_unhealthy and r.healthy_z is None:
        invalid(family, "reward.terminate_when_unhealthy", True,
                "only with reward.healthy_z (the range that defines healthy)")
    if kind == "goal" and r.max_speed is not None:
        invalid(family, "reward.max_speed", r.max_speed, "only for the kinds target_velocity "
                                                         "and direction (goal: max_distance)")
    if kind != "goal" and r.max_distance is not None:
        invalid(family, "reward.max_distance", r.max_distance, "only for the kind goal")
    return r


def _check_scalar(family: str, where: str, d: Any) -> dict:
    return scalar_distribution.check(
        family, where, d, "a mapping like {uniform: [low, high]}, {normal: [mean, std], "
        "min: ..., max: ...} or {choice: [v1, v2]}")


def _check_point(family: str, where: str, d: Any) -> dict:
    if not isinstance(d, dict) or set(d) != {"disk"}:
        invalid(family, where, d, "{disk: radius} (uniform in the disk of that radius)")
    return {"disk": _number(family, f"{where}.disk", d["disk"], minimum=0.0)}


def check_task(family: str, reward: Reward, spec: Any) -> dict:
    """The task distribution `spec` for `reward`'s kind: exactly one of the kind's task keys
    (`TASK_KEYS`), checked and normalised."""
    spec = thaw(spec)
    keys = TASK_KEYS[reward.kind]
    if not isinstance(spec, dict) or len(spec) != 1 or next(iter(spec)) not in keys:
        invalid(family, "task", spec, f"a mapping with exactly one of {list(keys)} (the task "
                                      f"parameter of reward kind {reward.kind!r})")
    (key, d), = spec.items()
    check = _check_point if key == "goal" else _check_scalar
    return {key: check(family, f"task.{key}", d)}


def largest_abs(family: str, where: str, d: dict) -> float:
    """The largest |value| a scalar distribution draws (its clips where it has them)."""
    lo, hi = scalar_distribution.support(d)
    if not (math.isfinite(lo) and math.isfinite(hi)):
        invalid(family, where, d, "a bounded draw to derive the reward range from (give min "
                                  "and max, or declare reward_range)")
    return max(abs(lo), abs(hi))


def reward_range(family: str, reward: Reward, task: dict, ctrl_max: float,
                 n_bodies: int) -> tuple[float, float]:
    """(r_lo, r_hi): the per-step range that the cost clips each reward into.

    Args:
      ctrl_max: the largest |a|^2 of a clipped action (sum over actuators of the larger
        squared end of its ctrlrange).
      n_bodies: bodies whose cfrc_ext the contact cost sums (6 components each).
    """
    lo = -reward.ctrl_cost * ctrl_max
    f_lo, f_hi = reward.contact_force_range
    lo -= reward.contact_cost * n_bodies * 6 * max(f_lo * f_lo, f_hi * f_hi)
    hi = reward.survive
    (key, d), = task.items()
    if reward.kind == "goal":
        if reward.max_distance is None:
            invalid(family, "reward.max_distance", None, "a number > 0: the distance beyond "
                    "which a step's reward is clipped (the goal reward has no bound)")
        lo -= reward.weight * reward.max_distance
    else:
        if reward.max_speed is None:
            invalid(family, "reward.max_speed", None, "a number > 0: the speed beyond which a "
                    f"step's reward is clipped (the {reward.kind} reward has no bound)")
        scale = 1.0 if key == "angle" else largest_abs(family, f"task.{key}", d)
        if reward.kind == "target_velocity":
            lo -= reward.weight * (reward.max_speed + scale)
        else:
            lo -= reward.weight * reward.max_speed * scale
            hi += reward.weight * reward.max_speed * scale
    return float(lo), float(hi)


def sample(key: jax.Array, task: dict, base: EnvParams) -> EnvParams:
    """One task drawn from the checked distribution `task` (`base` for everything else)."""
    (name, d), = task.items()
    if name == "velocity":
        return base.replace(velocity=scalar_distribution.draw(key, d))
    if name == "direction":
        return base.replace(direction=jnp.stack([scalar_distribution.draw(key, d),
                                                 jnp.float32(0.0)]))
    if name == "angle":
        a = scalar_distribution.draw(key, d)
        return base.replace(direction=jnp.stack([jnp.cos(a), jnp.sin(a)]))
    kr, ka = jax.random.split(key)
    r = d["disk"] * jnp.sqrt(jax.random.uniform(kr, (), jnp.float32))
    a = 2.0 * jnp.pi * jax.random.uniform(ka, (), jnp.float32)
    return base.replace(goal=jnp.stack([r * jnp.cos(a), r * jnp.sin(a)]).astype(jnp.float32))


def task_param(task: dict, p: EnvParams) -> jax.Array:
    """f32[]: the scalar recorded per task: the velocity, the 1-D direction, the angle
    (atan2 of the direction), or the goal's distance from the origin."""
    (name, _), = task.items()
    if name == "velocity":
        return jnp.asarray(p.velocity, jnp.float32)
    if name == "direction":
        return jnp.asarray(p.direction[..., 0], jnp.float32)
    if name == "angle":
        return jnp.arctan2(p.direction[..., 1], p.direction[..., 0]).astype(jnp.float32)
    return jnp.linalg.norm(p.goal, axis=-1).astype(jnp.float32)


def evaluate(reward: Reward, q: Quantities, params: EnvParams) -> jax.Array:
    """f32[]: the step's reward (see the module doc) from its quantities."""
    if reward.kind == "target_velocity":
        main = -reward.weight * jnp.abs(q.velocity[0] - params.velocity)
    elif reward.kind == "direction":
        main = reward.weight * jnp.sum(params.direction * q.velocity)
    else:
        delta = q.position - params.goal
        dist = (jnp.sum(jnp.abs(delta)) if reward.norm == "l1"
                else jnp.sqrt(jnp.sum(jnp.square(delta))))
        main = -reward.weight * dist
    r = main - reward.ctrl_cost * q.ctrl - reward.contact_cost * q.contact
    if reward.survive:
        r = r + reward.survive * q.healthy.astype(jnp.float32)
    return r.astype(jnp.float32)
