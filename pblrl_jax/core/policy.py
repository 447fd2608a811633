"""The MLP policy over flat parameters, with categorical and diagonal-Gaussian heads.

PB-LRL puts a distribution over the *flat* weight vector theta: f32[d], so the policy is
exposed as pure functions of theta (`jax.flatten_util.ravel_pytree` over a flax module).
Action noise is drawn outside the policy (one batched draw per rollout) and passed in, which
keeps the per-step body of a rollout free of PRNG work.

Three implementations of the same policy (`KERNELS`, the config's static `kernels` field):
- "closed" (the default): "fast"'s forward pass and action draws, and the score gradient
  sum_r w_r grad log pi(a_r | s_r; theta) written out by hand (`Policy.score_grad`: the MLP's
  backward pass as three matmuls per layer, no autodiff); equal to autodiff's up to float
  rounding, so another arithmetic, not a bit-identical rewrite.
- "fast": tanh computed as 2 logistic(2x) - 1 (cheaper than XLA's CPU tanh), a categorical
  action drawn by inverse CDF from one uniform per step (Gumbel-max needs a uniform and two logs
  per action); the gradient by `jax.grad`. What runs made before "closed" used (their
  config.yaml says `kernels: fast`, so they resume exactly).
- "reference": `jnp.tanh` and Gumbel-max, what every run before the option used (a run
  directory whose config has no `kernels` key is read as "reference", so it resumes exactly).
They give the same distribution over actions and the same function and gradient up to float
rounding (tests/core/test_policy.py); "reference" draws another random stream. Learning agrees
within seed noise, not bit for bit. Their speeds: docs/RESULTS.md, "Throughput".
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree


KERNELS = ("closed", "fast", "reference")


def logistic_tanh(x: jax.Array) -> jax.Array:
    """tanh(x) as 2 logistic(2x) - 1: the same function (absolute error ~1e-7), ~4x cheaper
    than `jnp.tanh` on XLA's CPU backend. Autodiff goes through `lax.logistic`, whose derivative
    s (1 - s) is finite everywhere."""
    return 2.0 * jax.nn.sigmoid(2.0 * x) - 1.0


class MLP(nn.Module):
    """tanh MLP; for a Gaussian head also a state-independent log-std vector."""

    hidden: Sequence[int]
    out_dim: int
    gaussian: bool = False
    init_log_std: float = -0.5
    fast_tanh: bool = False  # `logistic_tanh` instead of jnp.tanh (the parameters are the same)

    @nn.compact
    def __call__(self, obs: jax.Array):
        act = logistic_tanh if self.fast_tanh else jnp.tanh
        x = obs
        for width in self.hidden:
            x = act(nn.Dense(width)(x))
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
      head: `(theta: f32[d], obs: f32[..., o]) -> head output` (logits, or (mean, log_std)):
        `apply(unravel(theta), obs)`.
      unravel: `theta -> params`, the flax parameter tree of theta (slices of it).
      apply: `(params, obs) -> head output`; a rollout unravels theta once, outside its loop,
        rather than slicing it again at every step.
      noise_shape: shape of the per-step noise for one action.
      noise: `(key, shape) -> f32[*shape, *noise_shape]` (discrete: one uniform per action
        ("fast") or a Gumbel per action ("reference"); continuous: standard normal per dim).
      act: `(head output, noise) -> action` (inverse CDF or Gumbel-max; mean + std * noise).
      log_prob: `(head output, action) -> f32[...]`.
      score_grad: `(theta: f32[d], obs: f32[R, o], actions: i32[R] | f32[R, a], weights: f32[R])
        -> f32[d]`, sum_r weights_r grad_theta log pi(actions_r | obs_r; theta) in closed form
        ("closed" kernels), or None: take `jax.grad` of `log_prob` (the other kernels).
    """

    n_params: int
    kind: str
    action_dim: int
    init_theta: Callable
    head: Callable
    unravel: Callable
    apply: Callable
    noise_shape: tuple
    noise: Callable
    act: Callable
    log_prob: Callable
    score_grad: Optional[Callable] = None


def make_policy(
    obs_dim: int, action_kind: str, action_dim: int, hidden: Sequence[int] = (32, 32),
    kernels: str = "closed",
) -> Policy:
    """Builds the 2x32 tanh MLP policy (or any `hidden`) for one action space, computed with
    `kernels` (`KERNELS`, see the module doc)."""
    if action_kind not in ("discrete", "continuous"):
        raise ValueError(f"action_kind={action_kind!r}; allowed: 'discrete', 'continuous'")
    if kernels not in KERNELS:
        raise ValueError(f"kernels={kernels!r}; allowed: {KERNELS}")
    gaussian = action_kind == "continuous"
    fast = kernels in ("fast", "closed")
    module = MLP(hidden=tuple(hidden), out_dim=action_dim, gaussian=gaussian, fast_tanh=fast)
    dummy = np.zeros((obs_dim,), np.float32)
    # The parameter structure and its unravel from shapes alone (`jax.eval_shape`, the key too):
    # an eager `module.init` would compile ~30 small programs before the first task, and an
    # eager `ravel_pytree` or `PRNGKey` one for each reshape and concatenation.
    shapes = jax.eval_shape(module.init, jax.ShapeDtypeStruct((2,), jnp.uint32), dummy)["params"]
    unravels = []

    def ravel(tree):
        flat, unravel = ravel_pytree(tree)
        unravels.append(unravel)  # static: the leaves' shapes and offsets, no traced value
        return flat

    flat = jax.eval_shape(ravel, shapes)
    unravel = unravels[0]

    def init_theta(key: jax.Array) -> jax.Array:
        return ravel_pytree(module.init(key, dummy)["params"])[0]

    def apply(params, obs: jax.Array):
        return module.apply({"params": params}, obs)

    def head(theta: jax.Array, obs: jax.Array):
        return apply(unravel(theta), obs)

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
    elif fast:
        def noise(key, shape):
            return jax.random.uniform(key, shape + (1,))

        def act(logits, u):
            # Inverse CDF: the action is the number of cumulative probabilities <= u. The
            # softmax and the running sum are written out over the (few, static) actions: the
            # same operations in the same order as `jax.nn.softmax` and `jnp.cumsum` (max, exp of
            # the difference, left-to-right sums, division), as elementwise ops that fuse into
            # the step instead of a reduction kernel each.
            ls = [logits[..., k] for k in range(action_dim)]
            m = functools.reduce(jnp.maximum, ls)
            e = [jnp.exp(x - jax.lax.stop_gradient(m)) for x in ls]
            total = functools.reduce(jnp.add, e)
            count, cdf = jnp.zeros(u.shape[:-1], jnp.int32), None
            for k in range(action_dim - 1):
                p_k = e[k] / total
                cdf = p_k if cdf is None else cdf + p_k
                count = count + (cdf <= u[..., 0]).astype(jnp.int32)
            return count
        noise_shape = (1,)
    else:
        def noise(key, shape):
            return jax.random.gumbel(key, shape + (action_dim,))

        def act(logits, g):
            return jnp.argmax(logits + g, axis=-1).astype(jnp.int32)
        noise_shape = (action_dim,)

    if not gaussian:
        def log_prob(logits, a):
            # A one-hot product, not take_along_axis: the latter's gradient is a scatter, which
            # is slow on CPU.
            logp = jax.nn.log_softmax(logits, axis=-1)
            return jnp.sum(logp * jax.nn.one_hot(a, action_dim, dtype=logp.dtype), axis=-1)

    return Policy(
        n_params=int(flat.shape[0]), kind=action_kind, action_dim=action_dim,
        init_theta=init_theta, head=head, unravel=unravel, apply=apply,
        noise_shape=noise_shape, noise=noise, act=act,
        log_prob=log_prob,
        score_grad=(functools.partial(_mlp_score_grad, unravel, len(hidden), gaussian)
                    if kernels == "closed" else None),
    )


def _mlp_score_grad(unravel: Callable, n_hidden: int, gaussian: bool, theta: jax.Array,
                    obs: jax.Array, actions: jax.Array, weights: jax.Array) -> jax.Array:
    """f32[d]: sum_r weights_r grad_theta log pi(actions_r | obs_r; theta) for the logistic-tanh
    `MLP` (obs: f32[R, o]; actions: i32[R] or f32[R, a]; weights: f32[R]), by hand.

    The forward pass keeps each layer's output y; the backward pass is, per layer, the
    gradient's two matmuls (y_in^T delta and delta W^T) and tanh's derivative 1 - y^2. For a
    categorical head d log pi / d logits = onehot(a) - softmax(logits); for the Gaussian head
    d / d mean = (a - mean) / std^2 and d / d log_std = z^2 - 1 with z = (a - mean) / std. The
    result is laid out as theta is (`ravel_pytree` of the same parameter tree).
    """
    p = unravel(theta)
    names = [f"Dense_{i}" for i in range(n_hidden + 1)]
    ys = [obs]
    for name in names[:-1]:
        ys.append(logistic_tanh(ys[-1] @ p[name]["kernel"] + p[name]["bias"]))
    out = ys[-1] @ p[names[-1]]["kernel"] + p[names[-1]]["bias"]
    w = weights[:, None]
    grads = {}
    if gaussian:
        inv_std = jnp.exp(-p["log_std"])
        z = (actions - out) * inv_std
        delta = w * z * inv_std
        grads["log_std"] = jnp.sum(w * (z * z - 1.0), axis=0)
    else:
        delta = w * (jax.nn.one_hot(actions, out.shape[-1], dtype=out.dtype)
                     - jax.nn.softmax(out, axis=-1))
    for i in range(n_hidden, -1, -1):
        grads[names[i]] = {"kernel": ys[i].T @ delta, "bias": jnp.sum(delta, axis=0)}
        if i:
            delta = (delta @ p[names[i]]["kernel"].T) * (1.0 - ys[i] * ys[i])
    return ravel_pytree(grads)[0]
