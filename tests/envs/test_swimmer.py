"""Swimmer-Vel (MJX, and the MuJoCo C backend) against gymnasium's Swimmer-v5, step by step.

MJX compiles slowly on CPU (~20 s per distinct step function), so the tests share two jitted
functions: one unbatched step and one step vmapped over tasks; the C backend's tests reuse the
unbatched MJX step and add one MJX rollout.
"""

import functools
import threading

import gymnasium as gym
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import swimmer
from envs.swimmer import EnvParams, EnvState


@functools.lru_cache(maxsize=None)
def _family(integrator="rk4", backend="mjx"):
    return envs.make("swimmer-vel", integrator=integrator, backend=backend)


@functools.lru_cache(maxsize=None)
def _jit_step(integrator="rk4", backend="mjx"):
    return jax.jit(_family(integrator, backend).env.step_env)


def _gym_env(integrator="rk4", seed=0):
    g = gym.make("Swimmer-v5").unwrapped
    g.model.opt.integrator = swimmer.INTEGRATORS[integrator]
    g.reset(seed=seed)
    return g


def _state_of(g):
    return EnvState(
        qpos=jnp.asarray(g.data.qpos, jnp.float32), qvel=jnp.asarray(g.data.qvel, jnp.float32),
        time=0,
    )


def test_model_equals_gymnasiums():
    """brax's swimmer.xml with our options is gymnasium's Swimmer-v5 model, field for field."""
    ours = swimmer.model_arrays(swimmer.swimmer_model("rk4"))
    theirs = swimmer.model_arrays(gym.make("Swimmer-v5").unwrapped.model)
    assert ours.keys() == theirs.keys()
    diff = [
        k for k in ours
        if ours[k].shape != theirs[k].shape or not np.array_equal(ours[k], theirs[k])
    ]
    assert diff == []  # names and the floor's bounding-volume tree aside
    assert swimmer.swimmer_model("euler").opt.integrator == mujoco.mjtIntegrator.mjINT_EULER


def _parity(integrator, n_steps, tol):
    fam = _family(integrator)
    step = _jit_step(integrator)
    g = _gym_env(integrator)
    params = EnvParams(v_goal=0.13)
    state = _state_of(g)
    np.testing.assert_allclose(np.asarray(fam.env.get_obs(state)), g._get_obs(), atol=1e-7)
    rng = np.random.default_rng(0)
    # Some actions leave [-1, 1]: MuJoCo clamps the control (ctrlrange), the env clips it.
    actions = rng.uniform(-1.3, 1.3, size=(n_steps, 2)).astype(np.float32)
    key = jax.random.PRNGKey(0)
    for t in range(n_steps):
        g_obs, _, g_term, g_trunc, info = g.step(actions[t].astype(np.float64))
        obs, state, rew, term, our_info = step(key, state, jnp.asarray(actions[t]), params)
        np.testing.assert_allclose(np.asarray(obs), g_obs, atol=tol, rtol=0, err_msg=f"step {t}")
        np.testing.assert_allclose(float(our_info["x_velocity"]), info["x_velocity"], atol=tol)
        a = np.clip(actions[t], -1, 1)
        want = -1.5 * abs(info["x_velocity"] - 0.13) - 1e-4 * np.sum(a.astype(np.float64) ** 2)
        np.testing.assert_allclose(float(rew), want, atol=1.5 * tol, err_msg=f"step {t}")
        assert not bool(term) and not g_term and not g_trunc
    np.testing.assert_allclose(np.asarray(state.qpos), g.data.qpos, atol=tol)


def test_rk4_matches_gymnasium_100_steps():
    _parity("rk4", 100, 1e-4)


@pytest.mark.slow
def test_euler_matches_mujoco_euler_100_steps():
    _parity("euler", 100, 1e-4)


def test_reward_formula_reset_and_vmap_over_tasks():
    """On the MuJoCo C backend: reset and reward are the env's own code whatever steps the
    physics (only `physics_step` differs), and MJX's vmapped step costs minutes to compile on
    CPU (its vmap is covered by tests/envs/test_gymnax_api.py's slow case and the loop's MJX run
    in tests/methods/test_methods_envs.py)."""
    fam = _family(backend="mujoco")
    n = 4
    params = jax.vmap(fam.sample_params)(jax.random.split(jax.random.PRNGKey(1), n))
    assert params.v_goal.shape == (n,)
    obs, state = jax.vmap(fam.env.reset_env)(jax.random.split(jax.random.PRNGKey(2), n), params)
    assert obs.shape == (n, 8) and obs.dtype == jnp.float32
    # Swimmer-v5's reset noise: U(-0.1, 0.1) on every qpos and qvel entry.
    assert np.all(np.abs(np.asarray(state.qpos)) <= 0.1)
    assert np.all(np.abs(np.asarray(state.qvel)) <= 0.1)
    want_obs = np.concatenate([state.qpos[:, 2:], state.qvel], 1)
    np.testing.assert_array_equal(np.asarray(obs), want_obs)
    step = jax.jit(jax.vmap(fam.env.step_env, in_axes=(None, 0, 0, 0)))
    actions = jnp.array([[0.5, -0.5], [2.0, 1.0], [-3.0, 0.2], [0.0, 0.0]], jnp.float32)
    obs2, state2, rew, term, info = step(jax.random.PRNGKey(0), state, actions, params)
    assert rew.shape == (n,) and not bool(jnp.any(term))
    v = (np.asarray(state2.qpos[:, 0], np.float64) - np.asarray(state.qpos[:, 0])) / 0.04
    np.testing.assert_allclose(np.asarray(info["x_velocity"]), v, rtol=1e-5, atol=1e-6)
    a = np.clip(np.asarray(actions, np.float64), -1, 1)
    want = -1.5 * np.abs(v - np.asarray(params.v_goal)) - 1e-4 * np.sum(a**2, 1)
    np.testing.assert_allclose(np.asarray(rew), want, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(state2.time), np.ones(n))
    # The batched step equals the unbatched one (the same physics, task by task).
    one = _jit_step(backend="mujoco")
    for i in range(n):
        s_i = jax.tree.map(lambda x: x[i], state)
        p_i = jax.tree.map(lambda x: x[i], params)
        o_i, _, r_i, _, _ = one(jax.random.PRNGKey(0), s_i, actions[i], p_i)
        np.testing.assert_allclose(np.asarray(o_i), np.asarray(obs2[i]), atol=1e-5)
        np.testing.assert_allclose(float(r_i), float(rew[i]), atol=1e-5)


def test_registry_entry():
    fam = envs.make("swimmer-vel", max_steps=300)
    assert (fam.obs_dim, fam.action_kind, fam.action_dim) == (8, "continuous", 2)
    assert fam.stochastic_step is False
    assert fam.never_terminates is True  # rollouts run one plain scan
    assert envs.make("cartpole-goal").never_terminates is False
    # the default backend is left out, so runs made before the option keep their identity
    assert fam.kwargs == {"v_min": 0.1, "v_max": 0.2, "integrator": "rk4"}
    lo, hi = fam.return_bounds
    assert hi == 0.0 and lo == pytest.approx(-300 * 1.5 * (0.2 + 0.6))
    v = jax.vmap(fam.sample_params)(jax.random.split(jax.random.PRNGKey(0), 2000)).v_goal
    assert float(v.min()) >= 0.1 and float(v.max()) <= 0.2
    assert abs(float(v.mean()) - 0.15) < 0.005
    assert envs.make("swimmer-vel", integrator="euler").env.integrator == "euler"
    assert envs.make("swimmer-vel").env is fam.env  # one MJX model per integrator
    with pytest.raises(ValueError, match="integrator"):
        envs.make("swimmer-vel", integrator="rk2")
    with pytest.raises(ValueError, match="v_max"):
        envs.make("swimmer-vel", v_min=0.3, v_max=0.2)
    assert "swimmer-vel" in envs.names()


def test_rollout_with_gaussian_policy():
    """The plain-scan rollout (never_terminates) equals the masked while_loop one bit for bit."""
    from pblrl_jax.core.policy import make_policy
    from pblrl_jax.core.rollout import rollout

    horizon = 50  # not a multiple of the block (20): the loop pads, the plain scan does not
    # MuJoCo C: the rollouts' structure does not depend on the backend, and MJX's two rollout
    # compiles take minutes (test_mujoco_backend_rollout_equals_mjx_rollout runs MJX's).
    fam = envs.make("swimmer-vel", max_steps=horizon, integrator="euler", backend="mujoco")
    pol = make_policy(8, "continuous", 2)
    theta = pol.init_theta(jax.random.PRNGKey(0))
    params = fam.sample_params(jax.random.PRNGKey(1))
    trajs = [
        jax.jit(lambda k, nt=nt: rollout(k, theta, fam.env, params, pol, 3, horizon,
                                         stochastic_step=False, never_terminates=nt))(
            jax.random.PRNGKey(2))
        for nt in (fam.never_terminates, False)
    ]
    traj = trajs[0]
    assert traj.rewards.shape == (horizon, 3) and bool(jnp.all(traj.mask))
    assert bool(jnp.all(jnp.isfinite(traj.rewards))) and bool(jnp.all(traj.rewards <= 0))
    lo, _ = fam.return_bounds
    assert bool(jnp.all(traj.returns > lo))
    for a, b in zip(jax.tree.leaves(trajs[0]), jax.tree.leaves(trajs[1])):
        assert a.shape == b.shape and a.dtype == b.dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# --- The MuJoCo C backend (backend="mujoco"): physics_step through jax.pure_callback. ---


def test_mujoco_backend_matches_gymnasium_and_mjx_100_steps():
    """C (float64 on the host, state rounded to float32 each step) against gymnasium's float64
    run and against MJX (float32), in lockstep from gymnasium's reset state."""
    c_step, mjx_step = _jit_step("rk4", "mujoco"), _jit_step("rk4", "mjx")
    g = _gym_env("rk4")
    params = EnvParams(v_goal=0.13)
    c_state = mjx_state = _state_of(g)
    actions = np.random.default_rng(1).uniform(-1.0, 1.0, size=(100, 2)).astype(np.float32)
    key = jax.random.PRNGKey(0)
    for t in range(100):
        g_obs, _, _, _, info = g.step(actions[t].astype(np.float64))
        obs, c_state, rew, term, c_info = c_step(key, c_state, jnp.asarray(actions[t]), params)
        m_obs, mjx_state, m_rew, _, _ = mjx_step(key, mjx_state, jnp.asarray(actions[t]), params)
        want = -1.5 * abs(info["x_velocity"] - 0.13) - 1e-4 * np.sum(actions[t] ** 2.0)
        np.testing.assert_allclose(np.asarray(obs), g_obs, atol=1e-4, rtol=0, err_msg=f"step {t}")
        np.testing.assert_allclose(float(c_info["x_velocity"]), info["x_velocity"], atol=1e-4)
        np.testing.assert_allclose(float(rew), want, atol=1.5e-4, err_msg=f"step {t}")
        np.testing.assert_allclose(np.asarray(obs), np.asarray(m_obs), atol=1e-4, rtol=0)
        np.testing.assert_allclose(float(rew), float(m_rew), atol=1.5e-4)
        assert not bool(term)
    np.testing.assert_allclose(np.asarray(c_state.qpos), g.data.qpos, atol=1e-4)
    np.testing.assert_allclose(np.asarray(c_state.qvel), g.data.qvel, atol=1e-4)
    assert c_state.qpos.dtype == jnp.float32 and c_state.qvel.dtype == jnp.float32


class _CountingStepper:
    """Wraps a MuJoCoStepper, recording the qpos shape of every host call."""

    def __init__(self, inner):
        self.inner, self.shapes = inner, []

    def __call__(self, qpos, qvel, ctrl):
        self.shapes.append(np.shape(qpos))
        return self.inner(qpos, qvel, ctrl)


def test_mujoco_backend_nested_vmap_is_one_host_call():
    """jit(vmap(vmap(step_env))) over a [2, 3] batch: one host call with the whole batch, equal
    to unbatched calls (the host computes each row alike, so equal bit for bit)."""
    env = swimmer.SwimmerVel("rk4", "mujoco")  # its own stepper, so the calls can be counted
    env.stepper = counter = _CountingStepper(env.stepper)
    params = EnvParams(v_goal=jnp.array([[0.1, 0.15, 0.2], [0.12, 0.14, 0.18]], jnp.float32),
                       max_steps_in_episode=jnp.full((2, 3), 300))
    keys = jax.random.split(jax.random.PRNGKey(3), 6).reshape(2, 3, -1)
    _, state = jax.vmap(jax.vmap(env.reset_env))(keys, params)
    actions = jax.random.uniform(jax.random.PRNGKey(4), (2, 3, 2), jnp.float32, -1.0, 1.0)
    step2 = jax.jit(jax.vmap(jax.vmap(env.step_env, in_axes=(None, 0, 0, 0)),
                             in_axes=(None, 0, 0, 0)))
    obs, state2, rew, _, _ = step2(jax.random.PRNGKey(0), state, actions, params)
    assert counter.shapes == [(2, 3, 5)]
    assert obs.shape == (2, 3, 8) and rew.shape == (2, 3) and state2.qpos.dtype == jnp.float32
    one = jax.jit(env.step_env)
    for i in range(2):
        for j in range(3):
            s_ij = jax.tree.map(lambda x: x[i, j], state)
            p_ij = jax.tree.map(lambda x: x[i, j], params)
            o, s, r, _, _ = one(jax.random.PRNGKey(0), s_ij, actions[i, j], p_ij)
            np.testing.assert_array_equal(np.asarray(o), np.asarray(obs[i, j]))
            np.testing.assert_array_equal(np.asarray(s.qvel), np.asarray(state2.qvel[i, j]))
            np.testing.assert_array_equal(np.asarray(r), np.asarray(rew[i, j]))
    # An unbatched argument (one action for the whole batch) is broadcast to the batch.
    counter.shapes.clear()
    shared = jax.jit(jax.vmap(env.physics_step, in_axes=(0, 0, None)))
    qpos, qvel = shared(state.qpos[0], state.qvel[0], actions[0, 0])
    assert counter.shapes == [(3, 5)]
    want = env.stepper.inner(np.asarray(state.qpos[0]), np.asarray(state.qvel[0]),
                             np.broadcast_to(np.asarray(actions[0, 0]), (3, 2)))
    np.testing.assert_array_equal(np.asarray(qpos), want[0])
    np.testing.assert_array_equal(np.asarray(qvel), want[1])


def test_mujoco_stepper_no_warm_start_carried_and_threads():
    """From a state at a joint limit (the solver active): each call starts from
    qacc_warmstart = 0 (the same result after another call), equals mj_step on a fresh MjData,
    and is the same with worker threads and from concurrent calling threads."""
    m = swimmer.swimmer_model("rk4")
    stepper = swimmer.MuJoCoStepper(m)
    qpos = np.array([[0.0, 0.0, 0.3, 1.74, -1.74], [0.1, 0.0, 0.0, 0.2, 0.1]], np.float32)
    qvel = np.array([[0.0, 0.0, 0.0, 3.0, -3.0], [0.1, -0.1, 0.1, 0.0, 0.0]], np.float32)
    ctrl = np.array([[1.0, -1.0], [0.3, 0.5]], np.float32)
    first = stepper(qpos, qvel, ctrl)
    stepper(qpos[::-1], qvel[::-1], -ctrl)  # leaves a warm start behind in the MjData
    again = stepper(qpos, qvel, ctrl)
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a, b)
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:], d.ctrl[:] = qpos[0], qvel[0], ctrl[0]
    for _ in range(swimmer.FRAME_SKIP):
        mujoco.mj_step(m, d)
    assert d.nefc > 0  # the joint limit is active, so a warm start could have mattered
    np.testing.assert_array_equal(first[0][0], d.qpos.astype(np.float32))
    np.testing.assert_array_equal(first[1][0], d.qvel.astype(np.float32))
    threaded = swimmer.MuJoCoStepper(m, threads=2, min_rows=1)
    assert threaded.threads == 2
    for a, b in zip(first, threaded(qpos, qvel, ctrl)):
        np.testing.assert_array_equal(a, b)
    assert threaded._threaded is not None  # the worker pool stepped it
    # A batch of 64 rows, some at the joint limits: the worker pool, the calling thread and the
    # unmodified model (contact pipeline on) give the same bits.
    rng = np.random.default_rng(0)
    big_q = rng.uniform(-1.8, 1.8, (64, 5)).astype(np.float32)
    big_v = rng.uniform(-3.0, 3.0, (64, 5)).astype(np.float32)
    big_c = rng.uniform(-1.2, 1.2, (64, 2)).astype(np.float32)
    serial = swimmer.MuJoCoStepper(m, threads=0)
    assert serial.model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    assert not m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT  # m itself unchanged
    got_threaded = threaded(big_q, big_v, big_c)
    got_serial = serial(big_q, big_v, big_c)
    for row in range(64):
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:], d.ctrl[:] = big_q[row], big_v[row], big_c[row]
        for _ in range(swimmer.FRAME_SKIP):
            mujoco.mj_step(m, d)
        for got in (got_threaded, got_serial):
            np.testing.assert_array_equal(got[0][row], d.qpos.astype(np.float32))
            np.testing.assert_array_equal(got[1][row], d.qvel.astype(np.float32))
    # Two calling threads at once (the driver's seed groups): each has its own MjData.
    results = {}

    def run(i):
        results[i] = [stepper(qpos * (i + 1), qvel, ctrl) for _ in range(50)]

    workers = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    for i in range(2):
        want = stepper(qpos * (i + 1), qvel, ctrl)
        for got in results[i]:
            np.testing.assert_array_equal(got[0], want[0])
            np.testing.assert_array_equal(got[1], want[1])
    with pytest.raises(ValueError, match="threads=-1 is invalid: allowed an integer >= 0"):
        swimmer.MuJoCoStepper(m, threads=-1)
    with pytest.raises(ValueError, match="min_rows=0 is invalid: allowed an integer >= 1"):
        swimmer.MuJoCoStepper(m, min_rows=0)


def test_mujoco_backend_rollout_equals_mjx_rollout():
    """`pblrl_jax.core.rollout.rollout` (2 episodes, horizon 20, Gaussian policy) on both backends.
    Euler: MJX compiles it in about half RK4's time; the RK4 physics are compared step by step
    above."""
    from pblrl_jax.core.policy import make_policy
    from pblrl_jax.core.rollout import rollout

    horizon = 20
    pol = make_policy(8, "continuous", 2)
    theta = pol.init_theta(jax.random.PRNGKey(0))
    trajs = {}
    for backend in swimmer.BACKENDS:
        fam = envs.make("swimmer-vel", max_steps=horizon, integrator="euler", backend=backend)
        params = fam.sample_params(jax.random.PRNGKey(1))
        trajs[backend] = jax.jit(
            lambda k, fam=fam, params=params: rollout(k, theta, fam.env, params, pol, 2, horizon)
        )(jax.random.PRNGKey(2))
    c, m = trajs["mujoco"], trajs["mjx"]
    assert c.rewards.shape == (horizon, 2) and bool(jnp.all(c.mask))
    for a, b in zip(jax.tree.leaves(c), jax.tree.leaves(m)):
        assert a.shape == b.shape and a.dtype == b.dtype
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64),
                                   atol=1e-4, rtol=0)


def test_mujoco_backend_registry_entry():
    fam = envs.make("swimmer-vel", backend="mujoco")
    assert fam.kwargs == {"v_min": 0.1, "v_max": 0.2, "integrator": "rk4", "backend": "mujoco"}
    assert fam.env.backend == "mujoco" and fam.env.integrator == "rk4"
    assert fam.env is envs.make("swimmer-vel", backend="mujoco").env  # cached per backend
    assert fam.env is not envs.make("swimmer-vel").env
    assert envs.make("swimmer-vel").env.backend == "mjx"  # the default
    assert envs.make("swimmer-vel", integrator="euler", backend="mujoco").env.mj_model.opt \
        .integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert (fam.stochastic_step, fam.never_terminates) == (False, True)
    with pytest.raises(ValueError, match=r"backend='c' is invalid: allowed one of "
                                         r"\['mjx', 'mujoco'\]"):
        envs.make("swimmer-vel", backend="c")
    with pytest.raises(ValueError, match=r"backend='gpu'; allowed: \['mjx', 'mujoco'\]"):
        swimmer.SwimmerVel("rk4", "gpu")
    from pblrl_jax.core.config import Config, validate

    c = Config(env="swimmer-vel", env_kwargs={"backend": "mujoco"})
    validate(c)
    assert c.env_kwargs_dict["backend"] == "mujoco"
