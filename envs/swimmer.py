"""Swimmer-Vel: gymnasium's Swimmer-v5 physics on MuJoCo (MJX or C), with a target-velocity reward.

The model is brax's `envs/assets/swimmer.xml` (read from the installed brax package, not
copied), loaded with `mujoco.MjModel` and brought to gymnasium's Swimmer-v5 settings before
`mjx.put_model`:

- integrator RK4 (brax's file leaves MuJoCo's default, Euler; `integrator="euler"` keeps Euler,
  which is faster and not what gymnasium simulates), timestep 0.01, 4 substeps per env step
  (dt = 0.04) run in a `lax.scan`;
- solver iterations 100 (brax's file says 8; MuJoCo's default and gymnasium's is 100). They only
  matter when a joint limit (+-100 deg) is active;
- the floor's conaffinity and the links' condim as in gymnasium's file. No geom has a contype,
  so neither file has any contact: this changes no dynamics, it only makes the two models equal
  field for field (names aside), which the tests check.

Observation (8): qpos[2:] (body angle and the two joint angles) and qvel (5), as Swimmer-v5 with
`exclude_current_positions_from_observation=True`. The task (v_goal) is not observed.

Reset: qpos = init_qpos + U(-0.1, 0.1)^5 and qvel = init_qvel + U(-0.1, 0.1)^5, Swimmer-v5's
`reset_noise_scale=0.1` (init_qpos = init_qvel = 0 for this model).

Action: f32[2], clipped to [-1, 1]^2 by the env (the motors' ctrlrange). The policy's Gaussian
sample is not bounded: the rollout stores the unclipped sample and its log-probability is of the
unclipped sample; the env clips it before applying it and before the control cost. (gymnasium
charges the control cost on the unclipped action and lets MuJoCo clamp the control; for actions
inside [-1, 1] the two agree.)

Reward: -1.5 |v_x - v_goal| - 1e-4 ||clip(a)||^2, with v_x = (x_after - x_before) / dt computed
from qpos[0] as gymnasium computes `info["x_velocity"]`. The episode never terminates; it is
truncated by the horizon only.

The env state keeps only (qpos, qvel, time); each step rebuilds an `mjx.Data` from them. This
drops MuJoCo's solver warm start (`qacc_warmstart`), which changes nothing while no joint limit
is active and only within the solver's tolerance otherwise.

Backends (`backend=`, static like the integrator; only `physics_step` differs):
- "mjx" (default): the substeps in MJX, float32, traced into the caller's XLA program; the path
  for accelerators.
- "mujoco": the substeps in MuJoCo C, float64, on the host, through `jax.pure_callback`
  (`MuJoCoStepper`, the general stepper of `envs/mujoco_stepper.py` at 4 substeps): under any
  nesting of `vmap` the whole batch reaches one host call, which steps it with `mujoco.rollout`.
  It runs on the host CPU (under a GPU backend every env step would copy the batch to the host
  and back) and is not differentiable (no JVP rule); the learners never differentiate through
  the env (their gradients are of the log-probabilities of stored trajectories). As with MJX, each env step starts from qacc_warmstart = 0 (`rollout`
  zeroes it when no `initial_warmstart` is given) and carries it across its 4 substeps; time is 0.
"""

from __future__ import annotations

import importlib.util
import os
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from gymnax.environments import environment, spaces
from mujoco import mjx

from envs import mujoco_stepper
from envs.family import (BenchHints, TaskFamily, check_choice, check_number, check_order,
                         clipped_return_bounds)
# The general C stepper's pieces under the names Swimmer's callers have used.
from envs.mujoco_stepper import available_cores, full_physics_state, stepping_model  # noqa: F401

FRAME_SKIP = 4
TIMESTEP = 0.01
DT = FRAME_SKIP * TIMESTEP
RESET_NOISE_SCALE = 0.1
VEL_WEIGHT = 1.5
CTRL_COST_WEIGHT = 1e-4
INTEGRATORS = {"rk4": mujoco.mjtIntegrator.mjINT_RK4, "euler": mujoco.mjtIntegrator.mjINT_EULER}
BACKENDS = ("mjx", "mujoco")


def brax_swimmer_xml() -> str:
    """Path of brax's swimmer.xml in the installed brax package (brax is not imported)."""
    spec = importlib.util.find_spec("brax")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError(
            "Swimmer-Vel needs the brax package for its swimmer.xml (pip install brax)"
        )
    path = os.path.join(list(spec.submodule_search_locations)[0], "envs", "assets", "swimmer.xml")
    if not os.path.exists(path):
        raise FileNotFoundError(f"brax's swimmer model is missing: {path}")
    return path


def swimmer_model(integrator: str = "rk4") -> mujoco.MjModel:
    """brax's swimmer `MjModel` with gymnasium Swimmer-v5's options (see the module doc)."""
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator={integrator!r}; allowed: {sorted(INTEGRATORS)}")
    m = mujoco.MjModel.from_xml_path(brax_swimmer_xml())
    m.opt.integrator = INTEGRATORS[integrator]
    m.opt.timestep = TIMESTEP
    m.opt.iterations = 100
    m.geom_conaffinity[:] = 0
    m.body_conaffinity[:] = 0
    m.geom_condim[1:] = 1
    return m


class MuJoCoStepper(mujoco_stepper.MuJoCoStepper):
    """Swimmer's host stepper: `envs.mujoco_stepper.MuJoCoStepper` with FRAME_SKIP substeps and
    (qpos, qvel) out (its `mujoco.rollout` path).

    Args:
      m: the model (`swimmer_model`). threads, min_rows: as the general stepper's.
    """

    def __init__(self, m: mujoco.MjModel, threads: int | str = "auto", min_rows: int = 16):
        super().__init__(m, FRAME_SKIP, threads=threads, min_rows=min_rows)


@struct.dataclass
class EnvParams(environment.EnvParams):
    """Swimmer-Vel task: the target forward velocity (m/s)."""

    v_goal: float = 0.15
    max_steps_in_episode: int = 1000


@struct.dataclass
class EnvState(environment.EnvState):
    """qpos f32[5] (x, y, body angle, joint 1, joint 2), qvel f32[5], and the step count."""

    qpos: jax.Array
    qvel: jax.Array
    time: int


class SwimmerVel(environment.Environment[EnvState, EnvParams]):
    """Swimmer-v5 (MJX or C) with reward -1.5 |v_x - v_goal| - 1e-4 ||a||^2 (see the module doc).

    Args:
      integrator: "rk4" (gymnasium's, default) or "euler" (faster). Static: it picks the model.
      backend: "mjx" (default) or "mujoco" (MuJoCo C on the host through a callback; see the
        module doc). Static: it picks `physics_step`; everything else is shared.
    """

    # Static traits read by `pblrl_jax.core.rollout.rollout`: step_env ignores its key, and
    # `terminated` is always False, so rollouts run the horizon as one plain scan.
    stochastic_step = False
    never_terminates = True

    def __init__(self, integrator: str = "rk4", backend: str = "mjx"):
        super().__init__()
        if backend not in BACKENDS:
            raise ValueError(f"backend={backend!r}; allowed: {sorted(BACKENDS)}")
        self.integrator = integrator
        self.backend = backend
        self.mj_model = swimmer_model(integrator)
        if backend == "mjx":
            self.mjx_model = mjx.put_model(self.mj_model)
            self._data0 = mjx.make_data(self.mjx_model)
        else:
            self.stepper = MuJoCoStepper(self.mj_model)
        self._init_qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        self._init_qvel = jnp.zeros((self.mj_model.nv,), jnp.float32)

    @property
    def default_params(self) -> EnvParams:
        return EnvParams()

    def physics_step(self, qpos: jax.Array, qvel: jax.Array, ctrl: jax.Array):
        """FRAME_SKIP MuJoCo steps from (qpos f32[5], qvel f32[5]) with control f32[2] held.

        Returns (qpos, qvel), f32[5] each. "mjx": a `lax.scan` of `mjx.step`; "mujoco": one
        `jax.pure_callback` into `self.stepper`.
        """
        if self.backend == "mujoco":
            return self._mujoco_physics_step(qpos, qvel, ctrl)
        d = self._data0.replace(qpos=qpos, qvel=qvel, ctrl=ctrl)

        def sub(d, _):
            return mjx.step(self.mjx_model, d), None

        d, _ = jax.lax.scan(sub, d, None, length=FRAME_SKIP)
        return d.qpos, d.qvel

    def _mujoco_physics_step(self, qpos: jax.Array, qvel: jax.Array, ctrl: jax.Array):
        """`physics_step` on MuJoCo C: one host call per batched step
        (`mujoco_stepper.host_physics_step`)."""
        return mujoco_stepper.host_physics_step(self.stepper, qpos, qvel, ctrl)

    def step_env(self, key: jax.Array, state: EnvState, action: Any, params: EnvParams):
        del key  # deterministic dynamics
        a = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
        qpos, qvel = self.physics_step(state.qpos, state.qvel, a)
        x_velocity = (qpos[0] - state.qpos[0]) / DT
        reward = goal_reward(x_velocity, a, params.v_goal)
        new_state = EnvState(qpos=qpos, qvel=qvel, time=state.time + 1)
        terminated = jnp.zeros((), jnp.bool_)
        info = {"x_velocity": x_velocity}
        return self.get_obs(new_state), new_state, reward, terminated, info

    def reset_env(self, key: jax.Array, params: EnvParams):
        kp, kv = jax.random.split(key)
        lo, hi = -RESET_NOISE_SCALE, RESET_NOISE_SCALE
        qpos = self._init_qpos + jax.random.uniform(kp, self._init_qpos.shape, jnp.float32, lo, hi)
        qvel = self._init_qvel + jax.random.uniform(kv, self._init_qvel.shape, jnp.float32, lo, hi)
        state = EnvState(qpos=qpos, qvel=qvel, time=0)
        return self.get_obs(state), state

    def get_obs(self, state: EnvState, params=None, key=None) -> jax.Array:
        return jnp.concatenate([state.qpos[2:], state.qvel]).astype(jnp.float32)

    def is_terminated(self, state: EnvState, params: EnvParams) -> jax.Array:
        return jnp.zeros((), jnp.bool_)

    @property
    def name(self) -> str:
        return "Swimmer-Vel"

    @property
    def num_actions(self) -> int:
        return 2

    def action_space(self, params: EnvParams | None = None) -> spaces.Box:
        return spaces.Box(-1.0, 1.0, (2,), jnp.float32)

    def observation_space(self, params: EnvParams | None = None) -> spaces.Box:
        return spaces.Box(-jnp.inf, jnp.inf, (8,), jnp.float32)


def goal_reward(x_velocity: jax.Array, action: jax.Array, v_goal: jax.Array) -> jax.Array:
    """-1.5 |v_x - v_goal| - 1e-4 ||a||^2 for an (already clipped) action."""
    ctrl = CTRL_COST_WEIGHT * jnp.sum(jnp.square(action), axis=-1)
    return (-VEL_WEIGHT * jnp.abs(x_velocity - v_goal) - ctrl).astype(jnp.float32)


def model_arrays(m: mujoco.MjModel) -> dict[str, np.ndarray]:
    """The numeric fields of an MjModel (for comparing two models; names excluded)."""
    out = {}
    for name in dir(m):
        if name.startswith("_") or name.startswith("name") or "bvh" in name:
            continue
        try:
            v = getattr(m, name)
        except Exception:  # noqa: BLE001 - some properties raise on models without that part
            continue
        if isinstance(v, np.ndarray):
            out[name] = v
    for name in dir(m.opt):
        v = getattr(m.opt, name)
        if not name.startswith("_") and isinstance(v, (int, float, np.ndarray)):
            out["opt." + name] = np.asarray(v)
    return out


# Swimmer-Vel's cost: per step r = -1.5 |v_x - v_goal| - 1e-4 ||a||^2 has no derivable lower
# bound (v_x is the physics'), so the cost clips each step's reward into the declared range
# [-1.5 (v_max + V_MARGIN), 0] (-1.2 per step at v_max = 0.2), which makes the return bounds
# (-1.2 H, 0) exact for the clipped return. Measured (RK4, v_goal = 0.15, docs/SWIMMER.md): mean
# |v_x - v_goal| per step is 0.25-0.34 for flax-initialised policies, 0.48 for uniform random
# actions, 0.62-0.93 for full-amplitude sinusoidal strokes; within a stroke |v_x| reaches
# ~2.8 m/s, and those steps are the ones clipped (`pblrl certify` reports the fraction).
V_MARGIN = 0.6
_ENVS: dict = {}


def swimmer_vel(max_steps: int = 300, v_min: float = 0.1, v_max: float = 0.2,
                integrator: str = "rk4", backend: str = "mjx") -> TaskFamily:
    """Swimmer-Vel: v_goal ~ U(v_min, v_max); `integrator` "rk4" (gymnasium's) or "euler";
    `backend` "mjx" (MJX, default) or "mujoco" (MuJoCo C on the host CPU, see the module doc)."""
    fam = "swimmer-vel"
    v_min = check_number(fam, "v_min", v_min, minimum=0.0)
    v_max = check_number(fam, "v_max", v_max, minimum=0.0)
    check_order(fam, "v_min", v_min, "v_max", v_max)
    check_choice(fam, "integrator", integrator, INTEGRATORS)
    check_choice(fam, "backend", backend, BACKENDS)
    # One env (one model) per (integrator, backend), so every family shares the jit caches.
    if (integrator, backend) not in _ENVS:
        _ENVS[integrator, backend] = SwimmerVel(integrator, backend)
    env = _ENVS[integrator, backend]
    base = env.default_params.replace(max_steps_in_episode=max_steps)

    def sample_params(key: jax.Array) -> EnvParams:
        return base.replace(v_goal=jax.random.uniform(key, (), jnp.float32, v_min, v_max))

    reward_range = (-VEL_WEIGHT * (max(abs(v_min), abs(v_max)) + V_MARGIN), 0.0)
    return TaskFamily(
        name=fam, env=env, sample_params=sample_params,
        task_param=lambda p: jnp.asarray(p.v_goal, jnp.float32),
        return_bounds=clipped_return_bounds(max_steps, reward_range), max_steps=max_steps,
        # backend only when not the default: Swimmer runs made before it existed keep their
        # identity (and resume).
        kwargs={"v_min": v_min, "v_max": v_max, "integrator": integrator,
                **({"backend": backend} if backend != "mjx" else {})},
        reward_range=reward_range, bench=_bench_hints(backend),
        # 25 span tasks x 10 seeds x L = 50 (C backend, 2 cores): 109 s at 10 tasks x 5 seeds
        # per call, slower at 2 x 1 (the default for XLA-stepped envs).
        span_batch=(10, False),
    )


def _bench_hints(backend: str) -> BenchHints:
    """`pblrl bench`'s sizes for Swimmer (a step costs ~100x CartPole's: few envs, 2 tasks, no
    100-seed run); the C backend's target, 1.6 s per task at 10 seeds, holds for Fig 5's
    config (`parallel_tasks: 25`; docs/SWIMMER.md)."""
    return BenchHints(
        reference=("gymnasium", "Swimmer-v5"),
        sizes=(("env_batch", 16), ("env_steps", 50), ("reps", 3), ("seeds", (1, 10)),
               ("tasks", 2)),
        task_seconds=(10, 1.6) if backend == "mujoco" else None)
