"""The MLP policy over flat parameters, with categorical and diagonal-Gaussian heads.

PB-LRL puts a distribution over the *flat* weight vector theta: f32[d], so the policy is
exposed as pure functions of theta (`jax.flatten_util.ravel_pytree` over a flax module).
Action noise is drawn outside the policy (one batched draw per rollout) and passed in, which
keeps the per-step body of a rollout free of PRNG work.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree


class MLP(nn.Module):
    """tanh MLP; for a Gaussian head also a state-independent log-std vector."""

    hidden: Sequence[int]
    out_dim: int
    gaussian: bool = False
    init_log_std: float = -0.5

    @nn.compact
    def __call__(self, obs: jax.Array):
        x = obs
        for width in self.hidden:
            x = jnp.tanh(nn.Dense(width)(x))
        out = nn.Dense(self.out_dim)(x)
        if self.gaussian:
            log_std = self.param(
                "log_std", nn.initializers.constant(self.init_log_std), (self.out_dim,)
            )
            return out, jnp.broadcast_to(log_std, out.shape)
        return out


@dataclasses.dataclass(frozen=True, eq=False)
class Policy:
    """A policy as pure functions of flat parameters.

    Attributes:
      n_params: d, the length of theta.
      kind: "discrete" or "continuous".
      action_dim: number of actions (discrete) or action size (continuous).
      init_theta: `key -> f32[d]`, flax's default initialisation, flattened.
      head: `(theta: f32[d], obs: f32[..., o]) -> head output` (logits, or (mean, log_std)).
      noise_shape: shape of the per-step noise for one action.
      noise: `(key, shape) -> noise` (Gumbel for discrete, standard normal for continuous).
      act: `(head output, noise) -> action` (Gumbel-max, or mean + std * noise).
      log_prob: `(head output, action) -> f32[...]`.
    """

    n_params: int
    kind: str
    action_dim: int
    init_theta: Callable
    head: Callable
    noise_shape: tuple
    noise: Callable
    act: Callable
    log_prob: Callable


def make_policy(
    obs_dim: int, action_kind: str, action_dim: int, hidden: Sequence[int] = (32, 32)
) -> Policy:
    """Builds the 2x32 tanh MLP policy (or any `hidden`) for one action space."""
    if action_kind not in ("discrete", "continuous"):
        raise ValueError(f"action_kind={action_kind!r}; allowed: 'discrete', 'continuous'")
    gaussian = action_kind == "continuous"
    module = MLP(hidden=tuple(hidden), out_dim=action_dim, gaussian=gaussian)
    dummy = jnp.zeros((obs_dim,), jnp.float32)
    variables = module.init(jax.random.PRNGKey(0), dummy)
    flat, unravel = ravel_pytree(variables["params"])

    def init_theta(key: jax.Array) -> jax.Array:
        return ravel_pytree(module.init(key, dummy)["params"])[0]

    def head(theta: jax.Array, obs: jax.Array):
        return module.apply({"params": unravel(theta)}, obs)

    if gaussian:
        def noise(key, shape):
            return jax.random.normal(key, shape + (action_dim,))

        def act(out, z):
            mean, log_std = out
            return mean + jnp.exp(log_std) * z

        def log_prob(out, a):
            mean, log_std = out
            return jnp.sum(
                -0.5 * ((a - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * jnp.log(2 * jnp.pi),
                axis=-1,
            )
        noise_shape = (action_dim,)
    else:
        def noise(key, shape):
            return jax.random.gumbel(key, shape + (action_dim,))

        def act(logits, g):
            return jnp.argmax(logits + g, axis=-1).astype(jnp.int32)

        def log_prob(logits, a):
            # A one-hot product, not take_along_axis: the latter's gradient is a scatter, which
            # is slow on CPU.
            logp = jax.nn.log_softmax(logits, axis=-1)
            return jnp.sum(logp * jax.nn.one_hot(a, action_dim, dtype=logp.dtype), axis=-1)
        noise_shape = (action_dim,)

    return Policy(
        n_params=int(flat.shape[0]), kind=action_kind, action_dim=action_dim,
        init_theta=init_theta, head=head, noise_shape=noise_shape, noise=noise, act=act,
        log_prob=log_prob,
    )
