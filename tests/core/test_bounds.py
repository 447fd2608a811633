import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq

from pblrl_jax.core import bounds

pytestmark = pytest.mark.unit  # fast: nothing here compiles a run


def _kl(q, p):
    out = 0.0
    if q > 0:
        out += q * np.log(q / p)
    if q < 1:
        out += (1 - q) * np.log((1 - q) / (1 - p))
    return out


def _kl_inv_ref(q, c):
    if _kl(q, 1 - 1e-15) <= c:
        return 1.0
    return brentq(lambda p: _kl(q, p) - c, q, 1 - 1e-15, xtol=1e-14, rtol=1e-14)


def test_kl_inverse_is_a_certified_upper_end():
    rng = np.random.default_rng(0)
    qs = np.concatenate([rng.uniform(0, 1, 300), [0.0, 1.0, 0.5, 1e-4, 0.9999]])
    cs = np.concatenate([rng.exponential(0.3, 300), [0.1, 0.0, 1e-6, 2.0, 0.01]])
    got = np.asarray(bounds.kl_inverse(jnp.asarray(qs, jnp.float32), jnp.asarray(cs, jnp.float32)))
    for q, c, g in zip(qs, cs, got):
        ref = _kl_inv_ref(float(np.float32(q)), float(np.float32(c)))
        assert g >= ref - 1e-7, (q, c, g, ref)  # never below the true inverse
        assert g <= ref + 2e-5, (q, c, g, ref)  # and tight


def test_kl_bernoulli_against_formula():
    rng = np.random.default_rng(1)
    q, p = rng.uniform(0.01, 0.99, 50), rng.uniform(0.01, 0.99, 50)
    want = [_kl(a, b) for a, b in zip(q, p)]
    np.testing.assert_allclose(bounds.kl_bernoulli(jnp.asarray(q), jnp.asarray(p)), want, rtol=1e-4)


def test_sqrt_bound_is_eq5():
    got = bounds.sqrt_bound(0.3, 2.0, 50, 0.01)
    want = 0.3 + np.sqrt((2.0 + np.log(2 * np.sqrt(50) / 0.01)) / 100)
    np.testing.assert_allclose(float(got), want, rtol=1e-6)


def test_kl_inverse_bound_never_above_sqrt_bound():
    rng = np.random.default_rng(2)
    cost = jnp.asarray(rng.uniform(0, 1, 500), jnp.float32)
    kl = jnp.asarray(rng.exponential(5.0, 500), jnp.float32)
    n = jnp.asarray(rng.integers(1, 200, 500), jnp.float32)
    delta = jnp.asarray(rng.uniform(1e-4, 0.5, 500), jnp.float32)
    a = bounds.kl_inverse_bound(cost, kl, n, delta)
    b = bounds.sqrt_bound(cost, kl, n, delta)
    assert bool(jnp.all(a <= b)) and bool(jnp.all(a >= cost))
