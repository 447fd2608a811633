"""Any brax environment as a lifelong task family, from a config alone (`brax/<name>`).

    env: brax/halfcheetah
    env_kwargs:
      backend: mujoco                   # mujoco (C, the CPU path) or mjx (the accelerator path)
      task: {velocity: {uniform: [0.0, 2.0]}}
      reward: {kind: target_velocity, ctrl_cost: 0.05, max_speed: 3.0}

The physics is brax's environment `name` (`brax.envs.get_environment(name, backend="mjx")`: its
model, solver options and substeps; `physics: gymnasium` takes gymnasium's v5 physics instead,
`envs.brax_models`), stepped on MJX or MuJoCo C (`envs.mujoco_env`); the observation is brax's
(qpos[exclude:] then qvel; `exclude_current_positions: false` observes every qpos), the
spaces the env's (ctrlrange, observation size). What each task draws and the reward it defines
are declared (`envs.locomotion_task`: target-velocity, direction and goal rewards from the
main body's velocity and position, the control cost, MuJoCo's contact forces, a survive bonus
and optional termination); the per-step reward range the cost clips into is derived from the
declaration (or given as `reward_range`), and the return bounds from it.

Every argument is checked here, with the one-line errors of the gymnax families (the value and
what is allowed). The env (hence its jit caches) is shared by all families of equal physics,
backend and reward.
"""

from __future__ import annotations

from typing import Any, Optional

import jax

from envs import brax_models, locomotion_task
from envs.family import BenchHints, TaskFamily, clipped_return_bounds, thaw
from envs.mujoco_env import BACKENDS, MuJoCoTaskEnv

PREFIX = "brax/"
PHYSICS = ("brax", "gymnasium")
INTEGRATORS = tuple(brax_models.INTEGRATORS)
# C-backend targets of `pblrl bench`: seconds per task at 10 seeds on 2 cores.
TASK_SECONDS = {"halfcheetah": 2.0, "ant": 4.0}
_ENVS: dict = {}


def _fail(name: str, key: str, value: Any, allowed: str):
    raise ValueError(f"env {name!r}: {key}={value!r} is invalid: allowed {allowed}")


def _env(env_name: str, physics: str, integrator: Optional[str], backend: str,
         reward: locomotion_task.Reward, exclude: int) -> MuJoCoTaskEnv:
    """The shared env of these settings (made on first use)."""
    key = (env_name, physics, integrator, backend, reward, exclude)
    if key not in _ENVS:
        phys = (brax_models.brax_physics(env_name) if physics == "brax"
                else brax_models.gymnasium_physics(env_name))
        model = phys.model
        if integrator is not None:
            model.opt.integrator = brax_models.INTEGRATORS[integrator]
        _ENVS[key] = MuJoCoTaskEnv(model, phys.frame_skip, reward, backend=backend,
                                   exclude=exclude, reset_noise_scale=phys.reset_noise_scale,
                                   name=f"{PREFIX}{env_name}")
    return _ENVS[key]


def brax_family(env_name: str, max_steps: int = 200, backend: str = "mjx",
                physics: str = "brax", integrator: Optional[str] = None,
                exclude_current_positions: bool = True, task: Optional[dict] = None,
                reward: Optional[dict] = None, reward_range: Optional[list] = None
                ) -> TaskFamily:
    """The task family `brax/<env_name>` (see the module doc).

    Args:
      env_name: a brax environment of `brax_models.LAYOUTS`.
      max_steps: the horizon (the return bounds' too).
      backend: "mjx" (default) or "mujoco" (MuJoCo C on the host CPU).
      physics: "brax" (brax's model and MJX solver options) or "gymnasium" (gymnasium's v5
        model: `brax_models.GYMNASIUM`).
      integrator: None (the physics' own), "rk4" or "euler".
      exclude_current_positions: leave the root's horizontal coordinates out of the
        observation (gymnasium's and brax's default).
      task: the task distribution (`locomotion_task.check_task`).
      reward: the reward declaration (`locomotion_task.check_reward`).
      reward_range: [r_lo, r_hi], the per-step range the cost clips into; None: derived.
    """
    return make_family(env_name, max_steps, name=PREFIX + env_name, backend=backend,
                       physics=physics, integrator=integrator,
                       exclude_current_positions=exclude_current_positions, task=task,
                       reward=reward, reward_range=reward_range)


def make_family(env_name: str, max_steps: int, *, name: str, backend: str, physics: str,
                integrator: Optional[str], exclude_current_positions: bool,
                task: Optional[dict], reward: Optional[dict], reward_range: Optional[list],
                record: Optional[dict] = None) -> TaskFamily:
    """`brax_family`'s body, for it and the named families built on it (`envs.locomotion`):
    `name` is the family's (errors, records), `record` replaces the recorded task arguments (a
    named family records its own factory's)."""
    task, reward, reward_range = thaw(task), thaw(reward), thaw(reward_range)
    if env_name not in brax_models.LAYOUTS:
        raise ValueError(f"env={PREFIX + env_name!r} is invalid: allowed {PREFIX}<name> with name "
                         f"one of {sorted(brax_models.LAYOUTS)} (brax environments observed as "
                         f"qpos then qvel)")
    if backend not in BACKENDS:
        _fail(name, "backend", backend, f"one of {list(BACKENDS)}")
    if physics not in PHYSICS:
        _fail(name, "physics", physics, f"one of {list(PHYSICS)}")
    if physics == "gymnasium" and env_name not in brax_models.GYMNASIUM:
        _fail(name, "physics", physics, f"'brax' (gymnasium's physics exists for "
                                        f"{sorted(brax_models.GYMNASIUM)})")
    if integrator is not None and integrator not in INTEGRATORS:
        _fail(name, "integrator", integrator, f"one of {list(INTEGRATORS)} or null (the "
                                              f"physics' own)")
    if not isinstance(exclude_current_positions, bool):
        _fail(name, "exclude_current_positions", exclude_current_positions, "true or false")
    if reward is None:
        _fail(name, "reward", None, f"a mapping with kind one of {list(locomotion_task.KINDS)} "
                                    f"(envs/locomotion_task.py)")
    r = locomotion_task.check_reward(name, reward)
    t = locomotion_task.check_task(name, r, task)
    explicit = None if reward_range is None else locomotion_task.check_reward_range(
        name, reward_range)
    exclude = brax_models.LAYOUTS[env_name].exclude if exclude_current_positions else 0
    env = _env(env_name, physics, integrator, backend, r, exclude)
    rr = explicit or locomotion_task.reward_range(name, r, t, env.ctrl_max, env.mj_model.nbody)
    base = env.default_params.replace(max_steps_in_episode=max_steps)

    def sample_params(key: jax.Array):
        return locomotion_task.sample(key, t, base)

    gym_id = brax_models.GYMNASIUM.get(env_name) if physics == "gymnasium" else None
    target = TASK_SECONDS.get(env_name) if backend == "mujoco" else None
    kwargs = record if record is not None else {
        "backend": backend, "physics": physics, "integrator": integrator,
        "exclude_current_positions": exclude_current_positions, "task": t,
        "reward": r.to_dict(), "reward_range": None if explicit is None else list(explicit)}
    return TaskFamily(
        name=name, env=env, sample_params=sample_params,
        task_param=lambda p: locomotion_task.task_param(t, p),
        return_bounds=clipped_return_bounds(max_steps, rr), max_steps=max_steps,
        kwargs=kwargs, reward_range=rr,
        bench=BenchHints(
            reference=("gymnasium", gym_id) if gym_id else None,
            sizes=(("env_batch", 16), ("env_steps", 50), ("reps", 3), ("seeds", (1, 10)),
                   ("tasks", 2)),
            task_seconds=(10, target) if target else None),
        # An env stepped on the host pays per call: wide span calls (Swimmer's measurement).
        span_batch=(10, False),
    )
