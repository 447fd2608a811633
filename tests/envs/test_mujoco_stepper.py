"""The general MuJoCo C stepper (envs/mujoco_stepper.py): Swimmer's steps unchanged by the
generalisation, its two paths (mujoco.rollout, and per-row mj_step with xpos and contact forces)
the same physics bit for bit, and the extras as MuJoCo's data holds them after a step."""

import hashlib

import gymnasium as gym
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs import brax_models, mujoco_stepper, swimmer

# SHA-256 (first 16 hex digits) of 20 Swimmer C steps of 64 rows (below), computed with
# envs/swimmer.py before its stepper became envs/mujoco_stepper.py (commit 92414a7).
SWIMMER_DIGESTS = {"rk4": "ffb23a438e646f6f", "euler": "e7ed8af5ad4db988"}


def _swimmer_digest(integrator: str, threads: int) -> str:
    stepper = swimmer.MuJoCoStepper(swimmer.swimmer_model(integrator), threads=threads)
    rng = np.random.default_rng(0)
    q = rng.uniform(-1.8, 1.8, (64, 5)).astype(np.float32)  # some rows at the joint limits
    v = rng.uniform(-3.0, 3.0, (64, 5)).astype(np.float32)
    h = hashlib.sha256()
    for _ in range(20):
        c = rng.uniform(-1.2, 1.2, (64, 2)).astype(np.float32)
        q, v = stepper(q, v, np.clip(c, -1, 1))
        h.update(q.tobytes())
        h.update(v.tobytes())
    return h.hexdigest()[:16]


@pytest.mark.parametrize("integrator", ["rk4", "euler"])
def test_swimmer_steps_bit_identical_to_before(integrator):
    """The worker pool (64 rows on 2 threads) and the calling thread alike."""
    assert _swimmer_digest(integrator, threads=2) == SWIMMER_DIGESTS[integrator]
    assert _swimmer_digest(integrator, threads=0) == SWIMMER_DIGESTS[integrator]


def _ant_states(n: int, seed: int = 0):
    """n Ant-v5 states from random-action trajectories (feet on the floor, some falling)."""
    g = gym.make("Ant-v5", include_cfrc_ext_in_observation=False,
                 terminate_when_unhealthy=False).unwrapped
    g.reset(seed=seed)
    rng = np.random.default_rng(seed)
    qs, vs = [], []
    for _ in range(n):
        for _ in range(3):
            g.step(rng.uniform(-1, 1, 8))
        qs.append(g.data.qpos.copy())
        vs.append(g.data.qvel.copy())
    ctrl = rng.uniform(-1, 1, (n, 8))
    return (np.asarray(qs, np.float32), np.asarray(vs, np.float32), ctrl.astype(np.float32))


def test_per_row_path_equals_rollout_path_and_mj_step():
    """On gymnasium's Ant (contacts, RK4): mujoco.rollout, the per-row path with extras (one
    thread and two) and mj_step on a fresh MjData give the same bits; xpos and cfrc_ext are
    what MjData holds after mj_step and mj_rnePostConstraint."""
    m = brax_models.gymnasium_physics("ant").model
    q, v, c = _ant_states(40)
    plain = mujoco_stepper.MuJoCoStepper(m, 5, threads=0)
    rows = mujoco_stepper.MuJoCoStepper(m, 5, threads=0, bodies=(1,), contact_forces=True)
    pooled = mujoco_stepper.MuJoCoStepper(m, 5, threads=2, min_rows=4, bodies=(1,),
                                          contact_forces=True)
    assert not plain.per_row and rows.per_row
    assert rows.outputs == ("qpos", "qvel", "xpos", "cfrc_ext")
    a, b, p = plain(q, v, c), rows(q, v, c), pooled(q, v, c)
    assert pooled._threaded is not None  # the worker pool stepped it
    for x, y, z in zip(a, b[:2], p[:2]):
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(x, z)
    for x, z in zip(b[2:], p[2:]):
        np.testing.assert_array_equal(x, z)
    assert b[2].shape == (40, 1, 3) and b[3].shape == (40, m.nbody, 6)
    touching = 0
    for i in range(40):
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:], d.ctrl[:] = q[i], v[i], c[i]
        mujoco.mj_step(m, d, 5)
        mujoco.mj_rnePostConstraint(m, d)
        touching += d.ncon > 0
        np.testing.assert_array_equal(a[0][i], d.qpos.astype(np.float32))
        np.testing.assert_array_equal(a[1][i], d.qvel.astype(np.float32))
        np.testing.assert_array_equal(b[2][i, 0], d.xpos[1].astype(np.float32))
        np.testing.assert_array_equal(b[3][i], d.cfrc_ext.astype(np.float32))
    assert touching >= 5  # contacts were active, so the contact forces were exercised


def test_host_physics_step_under_nested_vmap_is_one_call():
    m = brax_models.gymnasium_physics("halfcheetah").model
    inner = mujoco_stepper.MuJoCoStepper(m, 5, bodies=(1,))
    calls = []

    def counting(qpos, qvel, ctrl):
        calls.append(np.shape(qpos))
        return inner(qpos, qvel, ctrl)

    rng = np.random.default_rng(0)
    q = jnp.asarray(m.qpos0 + rng.uniform(-0.1, 0.1, (2, 3, m.nq)), jnp.float32)
    v = jnp.asarray(rng.normal(0, 0.1, (2, 3, m.nv)), jnp.float32)
    c = jnp.asarray(rng.uniform(-1, 1, (2, 3, m.nu)), jnp.float32)

    def one(q, v, c):
        return mujoco_stepper.host_physics_step(counting, q, v, c, inner.extra_shapes)

    out = jax.jit(jax.vmap(jax.vmap(one)))(q, v, c)
    assert calls == [(2, 3, m.nq)]
    assert [x.shape for x in out] == [(2, 3, m.nq), (2, 3, m.nv), (2, 3, 1, 3)]
    want = inner(np.asarray(q[1, 2]), np.asarray(v[1, 2]), np.asarray(c[1, 2]))
    for x, w in zip(out, want):
        np.testing.assert_array_equal(np.asarray(x[1, 2]), w)


def test_stepper_arguments_checked():
    m = brax_models.gymnasium_physics("halfcheetah").model
    with pytest.raises(ValueError, match=r"frame_skip=0 is invalid: allowed an integer >= 1"):
        mujoco_stepper.MuJoCoStepper(m, 0)
    with pytest.raises(ValueError, match=r"bodies=\[9\] is invalid: allowed body ids in \[0, 8\)"):
        mujoco_stepper.MuJoCoStepper(m, 5, bodies=(9,))
    with pytest.raises(ValueError, match="threads=-1 is invalid"):
        mujoco_stepper.MuJoCoStepper(m, 5, threads=-1)
