"""Every family's env is a full gymnax env: gymnax's own wrappers run over it (reset, jitted
steps with auto-reset, vmapped over a batch; spaces sample/contains; default_params)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnax.environments import environment
from gymnax.wrappers import FlattenObservationWrapper, LogWrapper

import envs

HORIZON = 3  # episodes truncate after 3 steps, so 5 steps cross one auto-reset
STEPS = 5
BATCH = 2
FAMILIES = [
    ("cartpole-goal", {}),
    ("lunarlander-goal", {}),
    # MJX's vmapped steps take minutes to compile on CPU: kept out of CI (-m slow); the wrappers
    # see the same env class with the C backend, and the loop's MJX run is in CI
    # (tests/methods/test_methods_envs.py).
    pytest.param(("swimmer-vel", {}), marks=pytest.mark.slow),
    ("swimmer-vel", {"backend": "mujoco"}),  # MuJoCo C through a host callback
    ("gymnax/Pendulum-v1", {"task": {"g": {"uniform": [9.0, 11.0]}}}),
    ("gymnax/Breakout-MinAtar", {"reward_range": [0.0, 1.0]}),  # [10, 10, 4] obs, flattened
]


def _ids(p):
    return p[0] + ("-" + p[1]["backend"] if "backend" in p[1] else "")


@pytest.fixture(scope="module", params=FAMILIES, ids=_ids)
def family(request):
    name, kw = request.param
    return envs.make(name, max_steps=HORIZON, **kw)


def _rollout(env, params, key):
    """reset + STEPS jitted steps, vmapped over BATCH: per step (obs, reward, done, log info)."""
    keys = jax.random.split(key, BATCH)

    def one(k):
        k_reset, k_run = jax.random.split(k)
        obs0, state = env.reset(k_reset, params)

        def body(state, k):
            k_act, k_step = jax.random.split(k)
            a = env.action_space(params).sample(k_act)
            obs, state, r, term, trunc, info = env.step(k_step, state, a, params)
            return state, (obs, r, term | trunc, info["returned_episode"],
                           info["returned_episode_returns"], a)

        _, out = jax.lax.scan(body, state, jax.random.split(k_run, STEPS))
        return obs0, out

    return jax.jit(jax.vmap(one))(keys)


def test_env_is_a_gymnax_environment(family):
    assert isinstance(family.env, environment.Environment)
    p = family.default_params
    assert int(p.max_steps_in_episode) == HORIZON
    obs, state = family.env.reset(jax.random.PRNGKey(0))  # params None: the env's defaults
    assert np.shape(obs) == (family.obs_dim,)


def test_gymnax_wrappers_auto_reset_vmapped(family):
    env = LogWrapper(FlattenObservationWrapper(family.env))
    params = family.sample_params(jax.random.PRNGKey(3))
    obs0, (obs, rew, done, returned, ep_ret, act) = _rollout(env, params, jax.random.PRNGKey(4))
    assert obs0.shape == (BATCH, family.obs_dim) and obs.shape == (BATCH, STEPS, family.obs_dim)
    assert obs.dtype == jnp.float32 and np.all(np.isfinite(obs))
    done, returned = np.asarray(done), np.asarray(returned)
    # The horizon truncates every episode at step HORIZON (index HORIZON - 1); earlier ends
    # are terminations. Auto-reset started a new one, which LogWrapper logged.
    assert done[:, HORIZON - 1].all()
    np.testing.assert_array_equal(returned, done)
    rew = np.asarray(rew)
    for b in range(BATCH):
        ends = np.flatnonzero(done[b])
        start = 0
        for e in ends:
            np.testing.assert_allclose(ep_ret[b, e], rew[b, start:e + 1].sum(), rtol=1e-5,
                                       atol=1e-5)
            start = e + 1
    space = family.env.action_space(params)
    assert np.all(jax.vmap(jax.vmap(space.contains))(act))


def test_steps_before_a_reset_are_the_loops_step_env(family):
    """Auto-reset wraps the very `step_env` the loop runs: gymnax's `step` (its step key is
    the first half of its key) equals `step_env` on a step that does not end the episode."""
    env, params = family.env, family.sample_params(jax.random.PRNGKey(5))
    k0, k1 = jax.random.split(jax.random.PRNGKey(6))
    obs, state = env.reset_env(k0, params)
    a = env.action_space(params).sample(k1)
    got = jax.jit(env.step)(k1, state, a, params)
    want = jax.jit(env.step_env)(jax.random.split(k1)[0], state, a, params)
    if not bool(got[3] | got[4]):
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[2], want[2])


def test_spaces_sample_and_contain(family):
    params = family.sample_params(jax.random.PRNGKey(7))
    env = family.env
    a_space, o_space = env.action_space(params), env.observation_space(params)
    keys = jax.random.split(jax.random.PRNGKey(8), 16)
    acts = jax.vmap(a_space.sample)(keys)
    assert np.all(jax.vmap(a_space.contains)(acts))
    if family.action_kind == "discrete":
        assert a_space.n == family.action_dim and acts.dtype == jnp.int32
    else:
        assert a_space.shape == (family.action_dim,)
    assert tuple(o_space.shape) == (family.obs_dim,)
    obs, _ = jax.vmap(env.reset_env, in_axes=(0, None))(keys, params)
    assert np.all(jax.vmap(o_space.contains)(obs))
    assert FlattenObservationWrapper(env).observation_space(params).shape == (family.obs_dim,)
