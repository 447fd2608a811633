import jax
import jax.numpy as jnp
import numpy as np

from pblrl_jax.methods.maml import adapt, post_adaptation_loss, split_episodes
from pblrl_jax.policy import make_policy
from pblrl_jax.rollout import Trajectory
from pblrl_jax.vpg import surrogate


def _fixed_traj(rng, h=6, e=3):
    return (
        Trajectory(obs=jnp.asarray(rng.normal(size=(h, e, 4))),
                   actions=jnp.asarray(rng.integers(0, 2, size=(h, e)), jnp.int32),
                   rewards=jnp.ones((h, e)), mask=jnp.ones((h, e), bool)),
        jnp.asarray(rng.normal(size=(h, e))),
    )


def test_meta_gradients_against_finite_differences():
    with jax.enable_x64(True):
        rng = np.random.default_rng(0)
        policy = make_policy(4, "discrete", 2, hidden=(8, 8))
        phi = jnp.asarray(rng.normal(size=policy.n_params) * 0.5)
        (ta, wa), (te, we) = _fixed_traj(rng), _fixed_traj(rng)
        lr = 0.5
        loss2 = lambda p: post_adaptation_loss(p, ta, wa, te, we, lr, policy, 2)
        g2 = jax.grad(loss2)(phi)
        h = 1e-6
        for _ in range(5):
            v = jnp.asarray(rng.normal(size=phi.shape))
            fd = (loss2(phi + h * v) - loss2(phi - h * v)) / (2 * h)
            np.testing.assert_allclose(float(g2 @ v), float(fd), rtol=1e-6, atol=1e-9)

        # Order 1 is the gradient of the outer loss at the adapted parameters.
        g1 = jax.grad(lambda p: post_adaptation_loss(p, ta, wa, te, we, lr, policy, 1))(phi)
        phi_a = adapt(phi, ta, wa, lr, policy, 2)
        want = jax.grad(lambda p: -surrogate(p, te, we, policy))(phi_a)
        np.testing.assert_allclose(g1, want, rtol=1e-10, atol=1e-12)
        # And the two orders really differ (the Hessian term is not negligible here).
        assert float(jnp.linalg.norm(g2 - g1)) > 1e-3 * float(jnp.linalg.norm(g1))


def test_split_episodes_keeps_budget():
    for e in range(2, 12):
        a, b = split_episodes(e)
        assert a + b == e and a >= 1 and b >= 1
