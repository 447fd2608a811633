"""The policy's kernels (`policy.KERNELS`): the same function, gradient and action distribution."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from pblrl_jax.core.policy import logistic_tanh, make_policy


def test_logistic_tanh_is_tanh_and_its_gradient_is_finite():
    x = np.concatenate([np.linspace(-12, 12, 20001), [-1e4, -100.0, 100.0, 1e4]]).astype(np.float32)
    y = np.asarray(jax.jit(logistic_tanh)(x))
    np.testing.assert_allclose(y, np.tanh(x.astype(np.float64)), rtol=0, atol=2.5e-7)
    g = np.asarray(jax.jit(jax.vmap(jax.grad(logistic_tanh)))(x))
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g, 1 - np.tanh(x.astype(np.float64)) ** 2, rtol=0, atol=1e-6)


@pytest.mark.parametrize("kind,dim", [("discrete", 2), ("discrete", 5), ("continuous", 2)])
def test_fast_and_reference_heads_agree(kind, dim):
    fast, ref = (make_policy(4, kind, dim, kernels=k) for k in ("fast", "reference"))
    theta = fast.init_theta(jax.random.PRNGKey(3))
    np.testing.assert_array_equal(theta, ref.init_theta(jax.random.PRNGKey(3)))
    theta = theta * 3.0  # larger weights: saturated units too
    obs = jax.random.normal(jax.random.PRNGKey(4), (256, 4)) * 2.0
    for a, b in zip(jax.tree.leaves(fast.head(theta, obs)), jax.tree.leaves(ref.head(theta, obs))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=5e-6)
    ga = jax.grad(lambda t: jnp.sum(jax.tree.leaves(fast.head(t, obs))[0] ** 2))(theta)
    gb = jax.grad(lambda t: jnp.sum(jax.tree.leaves(ref.head(t, obs))[0] ** 2))(theta)
    np.testing.assert_allclose(np.asarray(ga), np.asarray(gb), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("kernels", ["closed", "fast", "reference"])
@pytest.mark.parametrize("logits", [[0.3, -0.9], [1.0, -2.0, 0.0, 0.5, -30.0]])
def test_sampled_actions_follow_the_softmax(kernels, logits):
    """Chi-square test of 200,000 draws against softmax(logits), for both samplers; an action of
    probability ~1e-13 is never drawn."""
    pol = make_policy(1, "discrete", len(logits), kernels=kernels)
    n = 200_000
    logits = jnp.asarray(logits, jnp.float32)
    z = pol.noise(jax.random.PRNGKey(7), (n,))
    assert z.shape == (n,) + pol.noise_shape
    a = np.asarray(jax.jit(pol.act)(jnp.broadcast_to(logits, (n, len(logits))), z))
    p = np.asarray(jax.nn.softmax(logits), np.float64)
    counts = np.bincount(a, minlength=len(logits))
    keep = p > 1e-9
    assert counts[~keep].sum() == 0
    _, pval = stats.chisquare(counts[keep], n * p[keep] / p[keep].sum())
    assert pval > 1e-4


def test_unknown_kernels_are_named():
    with pytest.raises(ValueError, match=r"kernels='gpu'; allowed: \('closed', 'fast', 'reference'\)"):
        make_policy(4, "discrete", 2, kernels="gpu")


@pytest.mark.parametrize("kind,dim", [("discrete", 2), ("discrete", 5), ("continuous", 3)])
@pytest.mark.parametrize("hidden", [(32, 32), (8,), (16, 8, 4)])
def test_closed_form_score_gradient_is_autodiffs(kind, dim, hidden):
    """"closed"'s hand-written backward pass, sum_r w_r grad log pi(a_r | s_r), against
    `jax.grad` of the same weighted sum of "fast"'s log-probabilities (saturated units, signed
    weights, one to three hidden layers, both heads); its forward pass is "fast"'s, bit for bit."""
    closed, fast = (make_policy(6, kind, dim, hidden, kernels=k) for k in ("closed", "fast"))
    assert fast.score_grad is None
    k = jax.random.split(jax.random.PRNGKey(11), 4)
    theta = closed.init_theta(k[0]) * 2.0 + 0.3 * jax.random.normal(k[1], (closed.n_params,))
    obs = jax.random.normal(k[2], (97, 6)) * 2.0
    actions = (jax.random.randint(k[3], (97,), 0, dim) if kind == "discrete"
               else jax.random.normal(k[3], (97, dim)))
    w = jax.random.normal(k[0], (97,))
    for a, b in zip(jax.tree.leaves(closed.head(theta, obs)), jax.tree.leaves(fast.head(theta, obs))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    want = jax.grad(lambda t: jnp.sum(fast.log_prob(fast.head(t, obs), actions) * w))(theta)
    got = jax.jit(closed.score_grad)(theta, obs, actions, w)
    assert got.shape == (closed.n_params,)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5,
                               atol=1e-5 * float(jnp.max(jnp.abs(want))))
