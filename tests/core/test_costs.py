"""Costs lie in [0, 1] by construction for every task family, and their gradient is the gradient
of that same (clipped) cost."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct
from gymnax.environments import environment, spaces
from scipy import integrate

import envs
from envs.family import TaskFamily, clipped_return_bounds
from pblrl_jax.core import costs
from pblrl_jax.core.policy import make_policy
from pblrl_jax.core.rollout import Trajectory, rollout
from pblrl_jax.core.vpg import surrogate_grad


def open_loop(fam, actions, key):
    """Episodes of open-loop `actions` [E, H, ...] as a masked Trajectory (no auto-reset)."""
    env = fam.env
    n_ep = actions.shape[0]

    def episode(k, acts):
        k_p, k_r, k_s = jax.random.split(k, 3)
        params = fam.sample_params(k_p)
        obs, state = env.reset_env(k_r, params)

        def body(carry, xs):
            state, alive = carry
            a, k = xs
            _, new, r, term, _ = env.step_env(k, state, a, params)
            new = jax.tree.map(lambda n, o: jnp.where(alive, n, o), new, state)
            return (new, alive & ~term), (jnp.where(alive, r, 0.0), alive)

        keys = jax.random.split(k_s, acts.shape[0])
        _, (r, m) = jax.lax.scan(body, (state, jnp.bool_(True)), (acts, keys))
        return r, m

    r, m = jax.jit(jax.vmap(episode))(jax.random.split(key, n_ep), actions)
    h = actions.shape[1]
    return Trajectory(obs=jnp.zeros((h, n_ep, 1)), actions=jnp.swapaxes(actions, 0, 1),
                      rewards=jnp.swapaxes(r, 0, 1).astype(jnp.float32),
                      mask=jnp.swapaxes(m, 0, 1))


def unclipped_costs(traj, fam):
    lo, hi = fam.return_bounds
    return np.asarray((hi - jnp.sum(costs.cost_rewards(traj, fam), axis=0)) / (hi - lo))


def test_swimmer_costs_in_unit_interval_under_full_strokes():
    horizon = 60
    # MuJoCo C steps the same model as MJX (tests/envs/test_swimmer.py) at a fraction of the
    # compile; the costs' range is a property of the reward, not of the backend.
    fam = envs.make("swimmer-vel", max_steps=horizon, backend="mujoco")
    t = jnp.arange(horizon) * 0.04
    strokes = [jnp.stack([jnp.sin(w * t), jnp.cos(w * t)], -1) for w in (2.0, 3.0, 4.0)]
    rand = jax.random.uniform(jax.random.PRNGKey(0), (3, horizon, 2), minval=-1.0, maxval=1.0)
    traj = open_loop(fam, jnp.concatenate([jnp.stack(strokes), rand]), jax.random.PRNGKey(1))
    c = unclipped_costs(traj, fam)
    assert np.all((c >= 0.0) & (c <= 1.0)), c
    # The raw rewards do leave the declared per-step range (strokes reach -1.5 (|v_x| + v)), so
    # clipping at the step is what keeps the cost exact, and the clipped steps are counted.
    lo, _ = fam.return_bounds
    assert float(jnp.min(traj.rewards)) < fam.reward_range[0]
    assert 0.0 < float(costs.clipped_fraction(traj, fam)) < 1.0


def test_dense_lunarlander_costs_in_unit_interval():
    fam = envs.make("lunarlander-goal", reward="dense", max_steps=300)
    k = jax.random.PRNGKey(2)
    acts = jnp.concatenate([
        jax.random.randint(k, (4, 300), 0, 4),
        jnp.full((2, 300), 2), jnp.full((2, 300), 3), jnp.zeros((2, 300), jnp.int32),
    ]).astype(jnp.int32)
    traj = open_loop(fam, acts, jax.random.PRNGKey(3))
    c = unclipped_costs(traj, fam)
    assert np.all((c >= 0.0) & (c <= 1.0)), c
    # Without per-step clipping these returns leave any modest declared range.
    assert float(jnp.min(traj.returns)) < -400.0
    assert float(costs.clipped_fraction(traj, fam)) > 0.0


@pytest.mark.parametrize("name, kw", [("cartpole-goal", {}), ("cartpole-mass", {}),
                                      ("lunarlander-goal", {"reward": "sparse"})])
def test_exact_families_need_no_clipping(name, kw):
    fam = envs.make(name, max_steps=100, **kw)
    n = fam.action_dim
    acts = jax.random.randint(jax.random.PRNGKey(4), (8, 100), 0, n).astype(jnp.int32)
    acts = jnp.concatenate([acts, jnp.zeros((2, 100), jnp.int32)])
    traj = open_loop(fam, acts, jax.random.PRNGKey(5))
    assert fam.reward_range is None
    np.testing.assert_array_equal(np.asarray(costs.cost_rewards(traj, fam)),
                                  np.asarray(traj.rewards))
    c = unclipped_costs(traj, fam)
    assert np.all((c >= 0.0) & (c <= 1.0))
    assert float(costs.clipped_fraction(traj, fam)) == 0.0


def test_clipped_return_bounds():
    assert clipped_return_bounds(10, (-1.0, 0.0)) == (-10.0, 0.0)
    assert clipped_return_bounds(10, (-5.0, 5.0), (-100.0, 100.0)) == (-145.0, 145.0)
    assert clipped_return_bounds(10, (0.5, 1.0)) == (0.0, 10.0)  # short episodes: 0 from below
    with pytest.raises(ValueError, match="must contain"):
        clipped_return_bounds(10, (-5.0, 5.0), (-1.0, 1.0))


# ---------------------------------------------------------------------------------------------
# The cost gradient is the gradient of the clipped cost: a smooth one-step problem where the
# expected clipped cost is an integral we can evaluate.


@struct.dataclass
class _P(environment.EnvParams):
    max_steps_in_episode: int = 1


@struct.dataclass
class _S(environment.EnvState):
    time: int = 0


class OneStep(environment.Environment):
    """Observation 0.5; reward -a^2 for the one action a; the episode ends."""

    stochastic_step = False
    never_terminates = False

    @property
    def default_params(self):
        return _P()

    def reset_env(self, key, params):
        return jnp.full((1,), 0.5, jnp.float32), _S(time=0)

    def step_env(self, key, state, action, params):
        r = -jnp.sum(action ** 2)
        return jnp.full((1,), 0.5, jnp.float32), state, r, jnp.bool_(True), {}

    def action_space(self, params=None):
        return spaces.Box(-10.0, 10.0, (1,))

    def observation_space(self, params):
        return spaces.Box(-1.0, 1.0, (1,))


def test_cost_gradient_matches_finite_differences_of_the_clipped_cost():
    env = OneStep()
    fam = TaskFamily(name="one-step", env=env, sample_params=lambda k: env.default_params,
                     task_param=lambda p: jnp.float32(0.0), return_bounds=(-1.0, 0.0),
                     obs_dim=1, action_kind="continuous", action_dim=1, max_steps=1, kwargs={},
                     reward_range=(-1.0, 0.0))
    policy = make_policy(1, "continuous", 1, hidden=(4,))
    theta = policy.init_theta(jax.random.PRNGKey(0))
    # Shift the mean so that a^2 > 1 (the clipped region) carries real probability.
    theta = theta.at[-2].add(0.7)  # the output bias (before log_std)

    def expected_cost(th):
        """E[clip cost] = E[min(a^2, 1)] for a ~ N(m, s^2): quadrature (independent of ours)."""
        m, log_std = policy.head(jnp.asarray(th, jnp.float32), jnp.full((1,), 0.5))
        m, s = float(m[0]), float(np.exp(log_std[0]))
        f = lambda a: min(a * a, 1.0) * np.exp(-0.5 * ((a - m) / s) ** 2) / (s * np.sqrt(2 * np.pi))
        return integrate.quad(f, m - 12 * s, m + 12 * s, points=[-1.0, 1.0], limit=200)[0]

    def grad_estimate(key):
        traj = rollout(key, theta, env, env.default_params, policy, 4000, 1)
        return surrogate_grad(theta, traj, costs.cost_weights(traj, fam), policy)

    gs = np.asarray(jax.jit(jax.vmap(grad_estimate))(jax.random.split(jax.random.PRNGKey(1), 30)))
    rng = np.random.default_rng(0)
    for _ in range(3):
        v = rng.normal(size=theta.shape)
        v /= np.linalg.norm(v)
        th = np.asarray(theta, np.float64)
        eps = 1e-3
        fd = (expected_cost(th + eps * v) - expected_cost(th - eps * v)) / (2 * eps)
        est = gs @ v  # 30 independent estimates of the directional derivative
        se = est.std(ddof=1) / np.sqrt(len(est))
        assert abs(est.mean() - fd) < 4 * se + 1e-4, (est.mean(), fd, se)
