import jax
import jax.numpy as jnp
import numpy as np
import pytest
enable_x64 = jax.enable_x64

from pblrl_jax.core.distributions import DiagGaussian, ema, kl, reparameterize, sample

pytestmark = pytest.mark.unit  # fast: nothing here compiles a run


def _kl_full_cov(m0, v0, m1, v1):
    """KL(N(m0, S0) || N(m1, S1)) by the general multivariate formula (numpy, float64)."""
    s0, s1 = np.diag(v0), np.diag(v1)
    s1inv = np.linalg.inv(s1)
    d = m1 - m0
    k = len(m0)
    _, ld0 = np.linalg.slogdet(s0)
    _, ld1 = np.linalg.slogdet(s1)
    return 0.5 * (np.trace(s1inv @ s0) + d @ s1inv @ d - k + ld1 - ld0)


def test_kl_matches_multivariate_formula():
    rng = np.random.default_rng(0)
    for _ in range(20):
        d = int(rng.integers(1, 30))
        m0, m1 = rng.normal(size=d), rng.normal(size=d)
        lv0, lv1 = rng.normal(size=d), rng.normal(size=d)
        got = kl(DiagGaussian(jnp.asarray(m0, jnp.float32), jnp.asarray(lv0, jnp.float32)),
                 DiagGaussian(jnp.asarray(m1, jnp.float32), jnp.asarray(lv1, jnp.float32)))
        want = _kl_full_cov(m0, np.exp(lv0), m1, np.exp(lv1))
        np.testing.assert_allclose(float(got), want, rtol=1e-4, atol=1e-5)
    p = DiagGaussian(jnp.ones(5), jnp.zeros(5))
    assert float(kl(p, p)) == 0.0


def test_sample_moments():
    p = DiagGaussian(jnp.array([1.0, -2.0]), jnp.log(jnp.array([0.25, 4.0])))
    th, eps = jax.vmap(lambda k: sample(k, p))(jax.random.split(jax.random.PRNGKey(0), 20000))
    np.testing.assert_allclose(th.mean(0), [1.0, -2.0], atol=0.05)
    np.testing.assert_allclose(th.var(0), [0.25, 4.0], rtol=0.05)
    np.testing.assert_allclose(th, jax.vmap(reparameterize, (None, 0))(p, eps), rtol=1e-6)


def test_reparameterised_gradient_matches_finite_differences():
    """d/d(mu, log_var) of E_eps[f(mu + exp(log_var/2) eps)] for fixed eps, smooth f."""
    with enable_x64():
        rng = np.random.default_rng(1)
        d = 7
        eps = jnp.asarray(rng.normal(size=(16, d)))
        w = jnp.asarray(rng.normal(size=d))

        def objective(mu, log_var):
            th = jax.vmap(reparameterize, (None, 0))(DiagGaussian(mu, log_var), eps)
            return jnp.mean(jnp.sin(th @ w) + 0.1 * jnp.sum(th**2, axis=1))

        mu = jnp.asarray(rng.normal(size=d))
        lv = jnp.asarray(rng.normal(size=d) * 0.3)
        g_mu, g_lv = jax.grad(objective, argnums=(0, 1))(mu, lv)
        h = 1e-6
        for i in range(d):
            e = jnp.zeros(d).at[i].set(h)
            fd_mu = (objective(mu + e, lv) - objective(mu - e, lv)) / (2 * h)
            fd_lv = (objective(mu, lv + e) - objective(mu, lv - e)) / (2 * h)
            np.testing.assert_allclose(float(g_mu[i]), float(fd_mu), rtol=1e-6, atol=1e-8)
            np.testing.assert_allclose(float(g_lv[i]), float(fd_lv), rtol=1e-6, atol=1e-8)

        # The chain rule PB-LRL applies by hand: g_log_var = g_theta * eps * std / 2.
        def f_theta(th):
            return jnp.sin(th @ w)
        e0 = eps[0]
        g_th = jax.grad(f_theta)(reparameterize(DiagGaussian(mu, lv), e0))
        g_auto = jax.grad(lambda l: f_theta(reparameterize(DiagGaussian(mu, l), e0)))(lv)
        np.testing.assert_allclose(g_th * e0 * jnp.exp(lv / 2) / 2, g_auto, rtol=1e-10)


def test_ema_in_variance_space():
    p0 = DiagGaussian(jnp.zeros(3), jnp.log(jnp.ones(3)))
    p = DiagGaussian(jnp.ones(3) * 2, jnp.log(jnp.ones(3) * 3))
    q = ema(p0, p, 0.25)
    np.testing.assert_allclose(q.mu, 0.5, rtol=1e-6)
    np.testing.assert_allclose(q.var, 0.75 * 1 + 0.25 * 3, rtol=1e-6)
    np.testing.assert_allclose(ema(p0, p, 1.0).var, 3.0, rtol=1e-6)
