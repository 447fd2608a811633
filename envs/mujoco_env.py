"""`MuJoCoTaskEnv`: a gymnax environment over any MuJoCo model whose main body (body 1) hangs
from the world by a free joint or by slide joints, with a declared locomotion task
(`envs.locomotion_task`): the physics on MJX or MuJoCo C, the observation, the reset, and the
quantities the task's reward reads.

- Physics: `frame_skip` substeps per env step of the clipped action held (ctrlrange), on
  "mjx" (`mjx.step` in a `lax.scan`, float32, traced into the caller's program: the
  accelerator path) or "mujoco" (MuJoCo C on the host, `envs.mujoco_stepper`, float64 inside
  a step, float32 between steps). Each step starts from qacc_warmstart = 0 on both.
- State: (qpos, qvel, the main body's (x, y) as the reward reads it, time): only what the next
  step needs, so the loop's scans carry a few dozen floats per env.
- Observation: qpos[exclude:] then qvel (the root's horizontal coordinates left out); the task
  is never observed.
- Reset: qpos = qpos0 + U(-s, s), qvel = s N(0, 1) (gymnasium's HalfCheetah-v5 and Ant-v5,
  brax's halfcheetah and ant), s = `reset_noise_scale`.
- Quantities: v = ((x, y) after - before) / dt over the env step, with (x, y) from
  `reward.position` ("xpos": MuJoCo's data.xpos[1] after the step; "qpos": the root joint's
  coordinates); the clipped action's |a|^2; cfrc_ext after `mj_rnePostConstraint` (MJX:
  `mjx.rne_postconstraint`) where the reward has a contact cost; healthy from the root's z
  (`root_xyz`: qpos[2] of a free root) and finiteness.
"""

from __future__ import annotations

from typing import Any, Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from gymnax.environments import environment, spaces

from envs import locomotion_task, mujoco_stepper
from envs.locomotion_task import EnvParams, Quantities, Reward

BACKENDS = ("mjx", "mujoco")
MAIN_BODY = 1


@struct.dataclass
class EnvState(environment.EnvState):
    """qpos f32[nq], qvel f32[nv], the main body's position f32[2] as the reward reads it, and
    the step count."""

    qpos: jax.Array
    qvel: jax.Array
    position: jax.Array
    time: int


def root_coordinates(m: mujoco.MjModel) -> tuple[Optional[int], Optional[int], Optional[int]]:
    """(x, y, z) qpos addresses of the main body's root: a free joint's first three, or its slide
    joints along the world axes (None for an axis without one). ValueError for a model whose
    body 1 is not a child of the world with an identity frame rotation, or has a root joint of
    another kind before its slides (a hinge may follow them)."""
    if m.nbody < 2 or m.body_parentid[MAIN_BODY] != 0:
        raise ValueError("model: body 1 must be a child of the world")
    if not np.allclose(m.body_quat[MAIN_BODY], [1, 0, 0, 0]):
        raise ValueError("model: body 1's frame must not be rotated")
    start, n = m.body_jntadr[MAIN_BODY], m.body_jntnum[MAIN_BODY]
    if n < 1:
        raise ValueError("model: body 1 has no joint")
    if m.jnt_type[start] == mujoco.mjtJoint.mjJNT_FREE:
        a = int(m.jnt_qposadr[start])
        return a, a + 1, a + 2
    axes: list = [None, None, None]
    for j in range(start, start + n):
        if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_SLIDE:
            break
        axis = np.asarray(m.jnt_axis[j])
        k = int(np.argmax(np.abs(axis)))
        if not np.allclose(axis, np.eye(3)[k]):
            raise ValueError(f"model: joint {j} slides along {axis.tolist()}, not a world axis")
        axes[k] = int(m.jnt_qposadr[j])
    if all(a is None for a in axes):
        raise ValueError("model: body 1's first joint is neither free nor a slide")
    return tuple(axes)


class MuJoCoTaskEnv(environment.Environment[EnvState, EnvParams]):
    """A MuJoCo model stepped on MJX or C with a locomotion task's reward (see the module doc).

    Args:
      model: the physics (its options are what is simulated; not modified).
      frame_skip: substeps per env step.
      reward: the checked reward (`locomotion_task.check_reward`); it fixes which quantities a
        step computes (xpos, contact forces) and whether episodes terminate.
      backend: "mjx" or "mujoco".
      exclude: leading qpos entries left out of the observation.
      reset_noise_scale: s of the reset draw.
      name: the env's name.
    """

    stochastic_step = False

    def __init__(self, model: mujoco.MjModel, frame_skip: int, reward: Reward,
                 backend: str = "mjx", exclude: int = 0, reset_noise_scale: float = 0.1,
                 name: str = "MuJoCoTask"):
        super().__init__()
        if backend not in BACKENDS:
            raise ValueError(f"backend={backend!r}; allowed: {sorted(BACKENDS)}")
        self.mj_model = model
        self.frame_skip = int(frame_skip)
        self.dt = float(model.opt.timestep) * self.frame_skip
        self.reward = reward
        self.backend = backend
        self.exclude = int(exclude)
        self.reset_noise_scale = float(reset_noise_scale)
        self._name = name
        self.never_terminates = not reward.terminate_when_unhealthy
        self.root = root_coordinates(model)
        if reward.healthy_z is not None and self.root[2] is None:
            raise ValueError("reward.healthy_z needs a root with a z coordinate (a free joint "
                             "or a slide along z)")
        self._bodies = (MAIN_BODY,) if reward.position == "xpos" else ()
        lo, hi = np.asarray(model.actuator_ctrlrange, np.float32).T
        limited = np.asarray(model.actuator_ctrllimited, bool)
        self._ctrl_lo = jnp.asarray(np.where(limited, lo, -np.inf), jnp.float32)
        self._ctrl_hi = jnp.asarray(np.where(limited, hi, np.inf), jnp.float32)
        self.ctrl_max = float(np.sum(np.maximum(lo * lo, hi * hi)[limited])) if limited.all() \
            else float("inf")
        self._init_qpos = jnp.asarray(model.qpos0, jnp.float32)
        if backend == "mjx":
            from mujoco import mjx

            self.mjx_model = mjx.put_model(model)
            self._data0 = mjx.make_data(self.mjx_model)
        else:
            self.stepper = mujoco_stepper.MuJoCoStepper(
                model, self.frame_skip, bodies=self._bodies,
                contact_forces=reward.needs_contact_forces)

    @property
    def default_params(self) -> EnvParams:
        return EnvParams()

    def physics_step(self, qpos: jax.Array, qvel: jax.Array, ctrl: jax.Array):
        """`frame_skip` substeps from (qpos f32[nq], qvel f32[nv]) with control f32[nu] held.

        Returns (qpos, qvel, xpos f32[len(bodies), 3] or None, cfrc_ext f32[nbody, 6] or None):
        xpos of the main body where the reward reads "xpos", cfrc_ext where it has a contact
        cost (both as MuJoCo's data holds them after the step)."""
        want_cfrc = self.reward.needs_contact_forces
        if self.backend == "mujoco":
            out = mujoco_stepper.host_physics_step(self.stepper, qpos, qvel, ctrl,
                                                   self.stepper.extra_shapes)
            qpos, qvel, rest = out[0], out[1], list(out[2:])
            xpos = rest.pop(0) if self._bodies else None
            cfrc = rest.pop(0) if want_cfrc else None
            return qpos, qvel, xpos, cfrc
        from mujoco import mjx

        d = self._data0.replace(qpos=qpos, qvel=qvel, ctrl=ctrl)

        def sub(d, _):
            return mjx.step(self.mjx_model, d), None

        d, _ = jax.lax.scan(sub, d, None, length=self.frame_skip)
        xpos = d.xpos[jnp.asarray(self._bodies)] if self._bodies else None
        cfrc = mjx.rne_postconstraint(self.mjx_model, d).cfrc_ext if want_cfrc else None
        return d.qpos, d.qvel, xpos, cfrc

    def root_xyz(self, qpos: jax.Array) -> jax.Array:
        """f32[3]: the main body's position from its root joint's coordinates (a free joint's
        own; else its body offset plus the slides), MuJoCo's xpos of it at that state."""
        m = self.mj_model
        free = m.jnt_type[m.body_jntadr[MAIN_BODY]] == mujoco.mjtJoint.mjJNT_FREE
        offset = np.zeros(3) if free else np.asarray(m.body_pos[MAIN_BODY], np.float64)
        xyz = [jnp.float32(o) if a is None else qpos[a] + jnp.float32(o)
               for a, o in zip(self.root, offset)]
        return jnp.stack(xyz).astype(jnp.float32)

    def root_position(self, qpos: jax.Array) -> jax.Array:
        """f32[2]: the (x, y) of `root_xyz`."""
        return self.root_xyz(qpos)[:2]

    def step_env(self, key: jax.Array, state: EnvState, action: Any, params: EnvParams):
        del key  # deterministic dynamics
        r = self.reward
        a = jnp.clip(jnp.asarray(action, jnp.float32), self._ctrl_lo, self._ctrl_hi)
        qpos, qvel, xpos, cfrc = self.physics_step(state.qpos, state.qvel, a)
        position = xpos[0, :2] if r.position == "xpos" else self.root_position(qpos)
        velocity = (position - state.position) / self.dt
        if cfrc is None:
            contact = jnp.float32(0.0)
        else:
            f = jnp.clip(cfrc, *r.contact_force_range)
            contact = jnp.sum(jnp.square(f))
        healthy = self.healthy(qpos, qvel)
        q = Quantities(velocity=velocity, position=position, ctrl=jnp.sum(jnp.square(a)),
                       contact=contact, healthy=healthy)
        reward = locomotion_task.evaluate(r, q, params)
        terminated = ~healthy if r.terminate_when_unhealthy else jnp.zeros((), jnp.bool_)
        new_state = EnvState(qpos=qpos, qvel=qvel, position=position, time=state.time + 1)
        info = {"x_velocity": velocity[0], "y_velocity": velocity[1],
                "x_position": position[0], "y_position": position[1]}
        return self.get_obs(new_state), new_state, reward, terminated, info

    def reset_env(self, key: jax.Array, params: EnvParams):
        kp, kv = jax.random.split(key)
        s = self.reset_noise_scale
        m = self.mj_model
        qpos = self._init_qpos + jax.random.uniform(kp, (m.nq,), jnp.float32, -s, s)
        qvel = s * jax.random.normal(kv, (m.nv,), jnp.float32)
        state = EnvState(qpos=qpos, qvel=qvel, position=self.root_position(qpos), time=0)
        return self.get_obs(state), state

    def get_obs(self, state: EnvState, params=None, key=None) -> jax.Array:
        return jnp.concatenate([state.qpos[self.exclude:], state.qvel]).astype(jnp.float32)

    def healthy(self, qpos: jax.Array, qvel: jax.Array) -> jax.Array:
        """bool[]: the state is finite and the root's z lies in `reward.healthy_z` (always True
        without `healthy_z`)."""
        r = self.reward
        if r.healthy_z is None:
            return jnp.ones((), jnp.bool_)
        z = self.root_xyz(qpos)[2]
        finite = jnp.all(jnp.isfinite(qpos)) & jnp.all(jnp.isfinite(qvel))
        return finite & (z >= r.healthy_z[0]) & (z <= r.healthy_z[1])

    def is_terminated(self, state: EnvState, params: EnvParams) -> jax.Array:
        """Whether `state` is unhealthy where the reward terminates such episodes."""
        if not self.reward.terminate_when_unhealthy:
            return jnp.zeros((), jnp.bool_)
        return ~self.healthy(state.qpos, state.qvel)

    @property
    def name(self) -> str:
        return self._name

    @property
    def num_actions(self) -> int:
        return int(self.mj_model.nu)

    def action_space(self, params: EnvParams | None = None) -> spaces.Box:
        return spaces.Box(self._ctrl_lo, self._ctrl_hi, (self.mj_model.nu,), jnp.float32)

    def observation_space(self, params: EnvParams | None = None) -> spaces.Box:
        n = self.mj_model.nq - self.exclude + self.mj_model.nv
        return spaces.Box(-jnp.inf, jnp.inf, (n,), jnp.float32)
