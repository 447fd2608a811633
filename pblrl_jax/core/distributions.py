"""Diagonal Gaussian distributions over flat policy parameters.

The paper's sigma is a variance: theta = mu + sqrt(sigma) * eps. We store `log_var` so that the
variance stays positive under unconstrained gradient steps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class DiagGaussian:
    """N(mu, diag(exp(log_var))).

    Attributes:
      mu: f32[d] mean.
      log_var: f32[d] log variance.
    """

    mu: jax.Array
    log_var: jax.Array

    @property
    def var(self) -> jax.Array:
        return jnp.exp(self.log_var)

    @property
    def std(self) -> jax.Array:
        return jnp.exp(0.5 * self.log_var)


def reparameterize(dist: DiagGaussian, eps: jax.Array) -> jax.Array:
    """theta: f32[d] = mu + exp(log_var / 2) * eps, differentiable in (mu, log_var)."""
    return dist.mu + jnp.exp(0.5 * dist.log_var) * eps


def sample(key: jax.Array, dist: DiagGaussian) -> tuple[jax.Array, jax.Array]:
    """Draws theta ~ dist. Returns (theta: f32[d], eps: f32[d]) with eps ~ N(0, I)."""
    eps = jax.random.normal(key, dist.mu.shape, dist.mu.dtype)
    return reparameterize(dist, eps), eps


def kl(p: DiagGaussian, q: DiagGaussian) -> jax.Array:
    """KL(p || q): f32[], a sum over the d coordinates.

    0.5 * sum(log_var_q - log_var_p + (var_p + (mu_p - mu_q)^2) / var_q - 1).
    """
    return 0.5 * jnp.sum(
        q.log_var - p.log_var + (jnp.exp(p.log_var) + (p.mu - q.mu) ** 2) / jnp.exp(q.log_var) - 1.0
    )


def ema(prior: DiagGaussian, target: DiagGaussian, lam: jax.Array) -> DiagGaussian:
    """Moves `prior` toward `target` by rate `lam`, in mean and in *variance* space (the paper's).

    mu0 <- (1 - lam) mu0 + lam mu; var0 <- (1 - lam) var0 + lam var.
    """
    mu = (1.0 - lam) * prior.mu + lam * target.mu
    var = (1.0 - lam) * prior.var + lam * target.var
    return DiagGaussian(mu=mu, log_var=jnp.log(var))
