"""CartPole-Goal / CartPole-Mass against gymnasium's CartPole-v1, step by step."""

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.cartpole import EnvState


def _gym_env(masscart):
    env = gym.make("CartPole-v1").unwrapped
    env.masscart = masscart
    env.total_mass = env.masspole + env.masscart
    env.polemass_length = env.masspole * env.length
    env.reset(seed=0)
    return env


@pytest.mark.parametrize("name,kw", [("cartpole-goal", {"s": 0.5}), ("cartpole-mass", {"std": 1.0})])
def test_transitions_match_gymnasium(name, kw):
    fam = envs.make(name, **kw)
    step = jax.jit(fam.env.step_env)
    rng = np.random.default_rng(0)
    for task in range(3):
        params = fam.sample_params(jax.random.PRNGKey(task))
        g = _gym_env(float(params.masscart))
        for t in range(60):
            # Copy a random state into both, then take one step with a random action.
            s = rng.uniform(-0.2, 0.2, size=4) * np.array([10, 5, 1, 5])
            a = int(rng.integers(2))
            g.state = s.copy()
            g_obs, g_rew, g_term, _, _ = g.step(a)
            x, x_dot, th, th_dot = (jnp.float32(v) for v in s)
            state = EnvState(x=x, x_dot=x_dot, theta=th, theta_dot=th_dot, time=0)
            obs, new_state, rew, term, _ = step(jax.random.PRNGKey(0), state, a, params)
            np.testing.assert_allclose(np.asarray(obs), g_obs, rtol=1e-5, atol=1e-5)
            assert bool(term) == bool(g_term)
            if name == "cartpole-mass":
                assert float(rew) == g_rew == 1.0
            else:
                want = np.exp(-abs(g_obs[0] - float(params.x_goal)))
                np.testing.assert_allclose(float(rew), want, rtol=1e-5)


def test_goal_reward_formula_and_task_not_observed():
    fam = envs.make("cartpole-goal", s=0.1)
    p = fam.sample_params(jax.random.PRNGKey(3))
    obs, state = fam.env.reset_env(jax.random.PRNGKey(0), p)
    obs2, state2, r, _, _ = fam.env.step_env(jax.random.PRNGKey(0), state, 1, p)
    np.testing.assert_allclose(float(r), np.exp(-abs(float(state2.x) - float(p.x_goal))), rtol=1e-6)
    assert obs.shape == (4,)
    np.testing.assert_array_equal(np.asarray(obs2), [state2.x, state2.x_dot, state2.theta, state2.theta_dot])


def test_task_distributions():
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    goal = jax.vmap(envs.make("cartpole-goal", s=0.5).sample_params)(keys)
    assert abs(float(goal.x_goal.std()) - 0.5) < 0.03 and abs(float(goal.x_goal.mean())) < 0.03
    mass = jax.vmap(envs.make("cartpole-mass", mean=1.0, std=1.0, min_mass=0.1).sample_params)(keys)
    m = np.asarray(mass.masscart)
    assert m.min() == pytest.approx(0.1) and (m == np.float32(0.1)).mean() > 0.15  # floored tail
    np.testing.assert_allclose(np.asarray(mass.total_mass), m + 0.1, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(mass.polemass_length), 0.05, rtol=1e-6)


def test_registry_errors():
    with pytest.raises(ValueError, match="env='nope' is invalid: allowed one of \\['cartpole-goal'"):
        envs.make("nope")
    with pytest.raises(ValueError, match=r"unknown task argument\(s\) \['sigma'\]"):
        envs.make("cartpole-goal", sigma=1.0)
    with pytest.raises(ValueError, match="std=-1"):
        envs.make("cartpole-mass", std=-1.0)
    with pytest.raises(ValueError, match="s=True is invalid"):  # YAML's `true` is no number
        envs.make("cartpole-goal", s=True)
    fam = envs.make("cartpole-goal", max_steps=123)
    assert fam.return_bounds == (0.0, 123.0)
    # Each argument's default is written once, in its factory's signature.
    assert envs.task_kwargs("cartpole-goal") == {"s": 0.1, "mean": 0.0}
    assert envs.make("cartpole-mass").kwargs == envs.task_kwargs("cartpole-mass")
