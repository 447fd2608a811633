"""Vanilla policy gradient: reward-to-go, discount, baselines, and the fine-tuning loop."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from pblrl_jax.core.policy import Policy
from pblrl_jax.core.rollout import Trajectory, rollout

BASELINES = ("normalize", "time", "none")
# The direction part of each optimiser (see `make_optimizer`).
OPTIMIZERS = {"sgd": optax.identity, "adam": optax.scale_by_adam}


def reward_to_go(rewards: jax.Array, gamma: jax.Array) -> jax.Array:
    """R_t = sum_{s >= t} gamma^(s - t) r_s for f32[H, E] rewards (0 past an episode's end).

    One [H, H] matmul instead of a length-H reverse scan, which on CPU costs a loop iteration
    per step.
    """
    h = rewards.shape[0]
    idx = jnp.arange(h)
    lag = (idx[None, :] - idx[:, None]).astype(jnp.float32)
    disc = jnp.where(lag >= 0, jnp.power(gamma, jnp.maximum(lag, 0.0)), 0.0)
    return jnp.dot(disc, rewards, precision=jax.lax.Precision.HIGHEST)


def advantages(traj: Trajectory, gamma: jax.Array, baseline: str) -> jax.Array:
    """Per-step weights f32[H, E] for the score function, 0 where the mask is off.

    baseline:
      "normalize": discounted reward-to-go standardised over all valid steps of the batch
        (works with one episode per update).
      "time": reward-to-go minus the leave-one-out mean over the other episodes at the same time
        step (unbiased; needs E >= 2, else no baseline).
      "none": the discounted reward-to-go.
    """
    m = traj.mask.astype(jnp.float32)
    rtg = reward_to_go(traj.rewards, gamma)
    if baseline == "normalize":
        mean, std = reward_to_go_moments(rtg, m)
        adv = (rtg - mean) / (std + 1e-8)
    elif baseline == "time":
        adv = rtg - leave_one_out_mean(rtg)
    elif baseline == "none":
        adv = rtg
    else:
        raise ValueError(f"baseline={baseline!r}; allowed: {BASELINES}")
    return adv * m


def reward_to_go_moments(rtg: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(mean, std) of f32[H, E] reward-to-go over the valid steps (f32 `mask`): what the
    "normalize" baseline standardises with."""
    n = jnp.maximum(jnp.sum(mask), 1.0)
    mean = jnp.sum(rtg * mask) / n
    return mean, jnp.sqrt(jnp.sum(((rtg - mean) * mask) ** 2) / n)


def leave_one_out_mean(x: jax.Array) -> jax.Array:
    """For f32[H, E]: at each (t, e), the mean of x[t, e'] over e' != e (0 when E == 1).

    Reward-to-go is 0 after an episode ended, so a finished episode counts as return 0 from there
    on, which is its true remaining return.
    """
    e = x.shape[1]
    if e == 1:
        return jnp.zeros_like(x)
    return (jnp.sum(x, axis=1, keepdims=True) - x) / (e - 1)


def surrogate(theta: jax.Array, traj: Trajectory, weights: jax.Array, policy: Policy) -> jax.Array:
    """mean over episodes of sum_t log pi(a_t | s_t; theta) * weights_t (weights held fixed).

    Its gradient is the score-function estimate of the gradient of the weighted return.
    """
    out = policy.head(theta, traj.obs)
    logp = policy.log_prob(out, traj.actions)
    return jnp.sum(logp * jax.lax.stop_gradient(weights)) / traj.mask.shape[1]


def lvc_surrogate(theta: jax.Array, traj: Trajectory, weights: jax.Array,
                  policy: Policy) -> jax.Array:
    """mean over episodes of sum_t [pi(a_t | s_t; theta) / stop_grad(pi(a_t | s_t; theta))] *
    weights_t: the low-variance curvature (LVC) objective of Rothfuss et al. (2019, ProMP).

    Its gradient equals `surrogate`'s exactly (the ratio is 1 and its gradient grad log pi; its
    value is sum_t weights_t / E, not `surrogate`'s); its Hessian,
    sum_t (grad^2 log pi_t + grad log pi_t grad log pi_t^T) w_t, adds the per-step score
    products that `surrogate`'s lacks: the part of the expected objective's
    curvature that comes from the episodes' dependence on theta, without the cross-step terms
    (whose variance is large). Biased as a Hessian estimate, with lower variance than DiCE's.
    """
    out = policy.head(theta, traj.obs)
    logp = policy.log_prob(out, traj.actions)
    ratio = jnp.exp(logp - jax.lax.stop_gradient(logp))
    return jnp.sum(ratio * jax.lax.stop_gradient(weights)) / traj.mask.shape[1]


def surrogate_grad(
    theta: jax.Array, traj: Trajectory, weights: jax.Array, policy: Policy, block: int = 50
) -> jax.Array:
    """f32[d] gradient of `surrogate` in theta, summed over blocks of `block` steps.

    Only the blocks up to the longest episode are visited (a `fori_loop` with a traced trip
    count), so short episodes do not pay for a backward pass over the padded horizon. Each block's
    gradient is `policy.score_grad` where the kernels have one ("closed"), else `jax.grad` of the
    block's surrogate. The result equals `jax.grad(surrogate)` up to float rounding.
    """
    h = traj.mask.shape[0]
    block = max(1, min(block, h))
    n_blocks = -(-h // block)
    pad = n_blocks * block - h

    def padded(x):
        return jnp.pad(x, [(0, pad)] + [(0, 0)] * (x.ndim - 1))

    obs, actions, w = padded(traj.obs), padded(traj.actions), padded(weights)
    max_len = jnp.max(traj.lengths)
    used = (max_len + block - 1) // block
    e = traj.mask.shape[1]

    def sliced(b):
        t0 = b * block
        return tuple(jax.lax.dynamic_slice_in_dim(x, t0, block) for x in (obs, actions, w))

    if policy.score_grad is not None:
        def block_grad(b):
            o, a, wb = sliced(b)
            rows = block * e
            return policy.score_grad(theta, o.reshape((rows,) + o.shape[2:]),
                                     a.reshape((rows,) + a.shape[2:]), wb.reshape(rows) / e)
    else:
        def block_grad(b):
            o, a, wb = sliced(b)

            def block_loss(th):
                logp = policy.log_prob(policy.head(th, o), a)
                return jnp.sum(logp * jax.lax.stop_gradient(wb)) / e

            return jax.grad(block_loss)(theta)

    return jax.lax.fori_loop(0, used, lambda b, g: g + block_grad(b), jnp.zeros_like(theta))


def make_optimizer(name: str) -> optax.GradientTransformation:
    """The direction part of an optimiser; the (traced) learning rate is applied by the caller.

    Both "sgd" and "adam" end in `scale(-lr)` in optax, so scaling this direction by the learning
    rate ourselves is exactly `optax.sgd(lr)` / `optax.adam(lr)` while keeping lr a traced leaf.
    """
    if name not in OPTIMIZERS:
        raise ValueError(f"optimizer={name!r}; allowed: {sorted(OPTIMIZERS)}")
    return OPTIMIZERS[name]()


def finetune(
    key: jax.Array,
    theta: jax.Array,
    env,
    env_params,
    policy: Policy,
    *,
    n_episodes: int,
    episodes_per_update: int,
    horizon: int,
    alpha: jax.Array,
    gamma: jax.Array,
    optimizer: str,
    baseline: str,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Fine-tunes a copy of theta by VPG on one task.

    Runs n_episodes // episodes_per_update updates; each rolls out `episodes_per_update`
    episodes of the current parameters in parallel and takes one optimiser step (gradient ascent
    on the return) with learning rate alpha. The optimiser state starts fresh for every task.

    Returns:
      (theta_final: f32[d], returns: f32[n_episodes] in episode order, steps: i32[]).
    """
    if n_episodes % episodes_per_update:
        raise ValueError(
            f"finetune_episodes={n_episodes} must be a multiple of "
            f"episodes_per_update={episodes_per_update}"
        )
    n_updates = n_episodes // episodes_per_update
    opt = make_optimizer(optimizer)

    def update(carry, k):
        th, opt_state = carry
        traj = rollout(k, th, env, env_params, policy, episodes_per_update, horizon)
        w = advantages(traj, gamma, baseline)
        g = surrogate_grad(th, traj, w, policy)
        # Ascent on the return: feed -g to a minimising transform.
        direction, opt_state = opt.update(-g, opt_state, th)
        th = th - alpha * direction
        return (th, opt_state), (traj.returns, jnp.sum(traj.lengths))

    (theta, _), (rets, steps) = jax.lax.scan(
        update, (theta, opt.init(theta)), jax.random.split(key, n_updates)
    )
    return theta, rets.reshape(-1), jnp.sum(steps)
