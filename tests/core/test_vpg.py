import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from pblrl_jax.core.policy import make_policy
from pblrl_jax.core.rollout import Trajectory, rollout
from pblrl_jax.core.vpg import (advantages, finetune, lvc_surrogate, reward_to_go, surrogate,
                           surrogate_grad)
import envs


@struct.dataclass
class _BState:
    time: int = 0


class Bandit:
    """A one-step two-armed bandit with the gymnax step_env/reset_env API: arm 1 pays 1."""

    def reset_env(self, key, params):
        return jnp.ones((4,), jnp.float32), _BState()

    def step_env(self, key, state, action, params):
        return jnp.ones((4,)), state, (action == 1).astype(jnp.float32), jnp.bool_(True), {}


def _expected_return(policy, theta):
    return float(jax.nn.softmax(policy.head(theta, jnp.ones((4,))))[1])


def test_vpg_step_raises_expected_return_of_bandit():
    policy = make_policy(4, "discrete", 2)
    for seed in range(3):
        theta = policy.init_theta(jax.random.PRNGKey(seed))
        before = _expected_return(policy, theta)
        for opt, base in (("sgd", "time"), ("adam", "normalize")):
            new, rets, steps = finetune(
                jax.random.PRNGKey(10 + seed), theta, Bandit(), None, policy, n_episodes=64,
                episodes_per_update=64, horizon=3, alpha=jnp.float32(0.1), gamma=jnp.float32(0.99),
                optimizer=opt, baseline=base,
            )
            assert int(steps) == 64 and rets.shape == (64,)
            assert _expected_return(policy, new) > before + 1e-3


def test_reward_to_go_matches_loop():
    rng = np.random.default_rng(0)
    r = rng.normal(size=(13, 3)).astype(np.float32)
    got = np.asarray(reward_to_go(jnp.asarray(r), jnp.float32(0.9)))
    want = np.zeros_like(r)
    acc = np.zeros(3)
    for t in reversed(range(13)):
        acc = r[t] + 0.9 * acc
        want[t] = acc
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_rollout_masks_and_replay():
    fam = envs.make("cartpole-goal", max_steps=50)
    policy = make_policy(4, "discrete", 2)
    theta = policy.init_theta(jax.random.PRNGKey(0))
    params = fam.sample_params(jax.random.PRNGKey(1))
    traj = rollout(jax.random.PRNGKey(2), theta, fam.env, params, policy, 6, 50, block=7)
    m = np.asarray(traj.mask)
    lengths = m.sum(0)
    assert (lengths >= 1).all() and (lengths <= 50).all()
    for e in range(6):  # masks are a prefix; rewards vanish after the end
        assert m[: lengths[e], e].all() and not m[lengths[e]:, e].any()
        assert (np.asarray(traj.rewards)[lengths[e]:, e] == 0).all()
    # Replaying the recorded actions through the env reproduces observations and rewards.
    obs0 = np.asarray(traj.obs[0])
    for e in range(6):
        x, x_dot, th, th_dot = (jnp.float32(v) for v in obs0[e])
        state = envs.cartpole.EnvState(x=x, x_dot=x_dot, theta=th, theta_dot=th_dot, time=0)
        for t in range(lengths[e]):
            np.testing.assert_allclose(traj.obs[t, e], fam.env.get_obs(state), rtol=1e-6, atol=1e-7)
            _, state, r, done, _ = fam.env.step_env(None, state, traj.actions[t, e], params)
            np.testing.assert_allclose(traj.rewards[t, e], r, rtol=1e-6)
            assert bool(done) == (t == lengths[e] - 1 and lengths[e] < 50)


@pytest.mark.parametrize("kernels", ["closed", "fast", "reference"])
def test_blockwise_gradient_equals_full_gradient(kernels):
    """Blocks of 7 steps (the last one padded; "closed": its hand-written backward pass) against
    one `jax.grad` of the surrogate over the whole horizon."""
    fam = envs.make("cartpole-goal", max_steps=40)
    policy = make_policy(4, "discrete", 2, kernels=kernels)
    theta = policy.init_theta(jax.random.PRNGKey(0))
    traj = rollout(jax.random.PRNGKey(3), theta, fam.env, fam.sample_params(jax.random.PRNGKey(1)),
                   policy, 4, 40)
    w = advantages(traj, jnp.float32(0.99), "normalize")
    full = jax.grad(surrogate)(theta, traj, w, policy)
    blocks = surrogate_grad(theta, traj, w, policy, block=7)
    np.testing.assert_allclose(blocks, full, rtol=1e-4, atol=1e-6)


def test_lvc_takes_the_same_inner_step():
    """lvc_surrogate's gradient is surrogate's (so phi' and every episode of a MAML run with
    maml_estimator lvc are fixed_adaptation's); its value is the weights' sum, and its second
    derivative adds the per-step score products."""
    with jax.enable_x64(True):
        rng = np.random.default_rng(1)
        policy = make_policy(4, "discrete", 2, hidden=(8, 8))
        phi = jnp.asarray(rng.normal(size=policy.n_params) * 0.5)
        h, e = 6, 3
        ta = Trajectory(obs=jnp.asarray(rng.normal(size=(h, e, 4))),
                        actions=jnp.asarray(rng.integers(0, 2, size=(h, e)), jnp.int32),
                        rewards=jnp.ones((h, e)), mask=jnp.ones((h, e), bool))
        wa = jnp.asarray(rng.normal(size=(h, e)))
        np.testing.assert_allclose(lvc_surrogate(phi, ta, wa, policy),
                                   jnp.sum(wa) / wa.shape[1], rtol=1e-12)
        np.testing.assert_allclose(jax.grad(lvc_surrogate)(phi, ta, wa, policy),
                                   jax.grad(surrogate)(phi, ta, wa, policy), rtol=1e-12)
        v = jnp.asarray(rng.normal(size=phi.shape))
        hvp = lambda f: jax.jvp(jax.grad(lambda p: f(p, ta, wa, policy)), (phi,), (v,))[1]
        # The difference is sum_t (grad log pi_t . v) grad log pi_t w_t / E, computed directly.
        logp = lambda p: policy.log_prob(policy.head(p, ta.obs), ta.actions)  # [H, E]
        jac = jax.jacobian(logp)(phi)  # [H, E, d]
        want = jnp.einsum("hed,he->d", jac, (jac @ v) * wa) / wa.shape[1]
        np.testing.assert_allclose(hvp(lvc_surrogate) - hvp(surrogate), want, rtol=1e-9,
                                   atol=1e-12)
