"""Swimmer-Vel (MJX) against gymnasium's Swimmer-v5 (MuJoCo C), step by step.

MJX compiles slowly on CPU (~20 s per distinct step function), so the tests share two jitted
functions: one unbatched step and one step vmapped over tasks.
"""

import functools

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
def _family(integrator="rk4"):
    return envs.make("swimmer-vel", integrator=integrator)


@functools.lru_cache(maxsize=None)
def _jit_step(integrator="rk4"):
    return jax.jit(_family(integrator).env.step_env)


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
    fam = _family()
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
    # The batched step equals the unbatched one (same compiled physics, task by task).
    one = _jit_step()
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
    from pblrl_jax.policy import make_policy
    from pblrl_jax.rollout import rollout

    horizon = 50  # not a multiple of the block (20): the loop pads, the plain scan does not
    fam = envs.make("swimmer-vel", max_steps=horizon, integrator="euler")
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
