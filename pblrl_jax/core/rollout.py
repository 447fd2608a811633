"""Masked fixed-horizon rollouts: E episodes of one policy in parallel, no auto-reset.

Episodes stop at termination; a `lax.while_loop` writes into fixed-size [H, E] buffers and
exits as soon as every episode of the batch is done (under `vmap` over seeds: every episode of
every seed), so padding after the last episode ends costs nothing. Steps after an episode's end
have mask 0 and reward 0, and their observation is frozen at the last one; the env state is
parked at the episode's reset state (a valid state, so no garbage (NaN) can appear, and a cheap one
to step for contact physics), and the steps taken from it are thrown away.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp
from flax import struct

from pblrl_jax.core.policy import Policy


def env_traits(env) -> tuple[bool, bool]:
    """(stochastic_step, never_terminates) that a gymnax env declares as class attributes; the
    safe (True, False) for an env that declares neither."""
    return bool(getattr(env, "stochastic_step", True)), bool(getattr(env, "never_terminates", False))


@struct.dataclass
class Trajectory:
    """A batch of episodes, time-major.

    Attributes:
      obs: f32[H, E, o] observation at each step.
      actions: i32[H, E] (discrete) or f32[H, E, a] (continuous).
      rewards: f32[H, E], 0 after the episode ended.
      mask: bool[H, E], True while the episode is running (including its last step).
    """

    obs: jax.Array
    actions: jax.Array
    rewards: jax.Array
    mask: jax.Array

    @property
    def returns(self) -> jax.Array:
        """f32[E] undiscounted return of each episode."""
        return jnp.sum(self.rewards, axis=0)

    @property
    def lengths(self) -> jax.Array:
        """i32[E] steps of each episode."""
        return jnp.sum(self.mask, axis=0, dtype=jnp.int32)


def rollout(
    key: jax.Array,
    theta: jax.Array,
    env,
    env_params,
    policy: Policy,
    n_episodes: int,
    horizon: int,
    block: int = 20,
    stochastic_step: Optional[bool] = None,
    never_terminates: Optional[bool] = None,
) -> Trajectory:
    """Runs `n_episodes` episodes of the policy `theta` in one task for at most `horizon` steps.

    The steps run in blocks of `block` (a `lax.scan`) inside a `lax.while_loop` over blocks that
    stops once every episode is done. Under `vmap` the loop's predicate is batched and JAX then
    selects the whole carry (buffers included) on every iteration; looping over blocks instead of
    steps pays that once per block (measured on 2 CPU cores: 85 us per step-iteration vmapped
    over 10 seeds, against 18 us unbatched).

    Args:
      key: PRNG key.
      theta: f32[d] flat policy parameters (shared by all episodes).
      env: a gymnax environment (its `reset_env` and `step_env` are used).
      env_params: the task's `EnvParams`.
      policy: from `make_policy`.
      n_episodes: E (static).
      horizon: H (static).
      block: steps per loop iteration (static).
      stochastic_step: whether `env.step_env` uses its key; if not, no step keys are drawn.
        Default (None): the env's own `stochastic_step` attribute (`env_traits`:
        True where the env does not declare it).
      never_terminates: the env's `terminated` is always False (static; e.g. Swimmer-Vel).
        Default (None): the env's own `never_terminates` attribute (False if undeclared). Then
        every episode runs the full horizon, and the steps run as one `lax.scan` of `horizon`
        steps: no while_loop, no masking, no freezing of the env state, no padding to whole
        blocks. The noise and step keys are the same per-block draws as the loop's, so the
        trajectory is the one the loop would produce (`terminated` is then not read).
    Returns:
      A `Trajectory` with [H, E] buffers.
    """
    block = max(1, min(block, horizon))
    k_reset, k_noise, k_step = jax.random.split(key, 3)
    obs0, state0 = jax.vmap(env.reset_env, in_axes=(0, None))(
        jax.random.split(k_reset, n_episodes), env_params
    )
    traits = env_traits(env)
    stochastic_step = traits[0] if stochastic_step is None else stochastic_step
    never_terminates = traits[1] if never_terminates is None else never_terminates
    run = _full_horizon if never_terminates else _until_all_done
    return run(theta, env, env_params, policy, obs0.astype(jnp.float32), state0, horizon, block,
               _BlockDraws(policy, k_noise, k_step, block, n_episodes, stochastic_step))


@dataclasses.dataclass(frozen=True)
class _BlockDraws:
    """Block b's action noise f32[block, E, ...] and step keys [block, E, 2]: drawn per block
    (fold_in of the rollout's keys), so blocks that never run cost nothing, and the same values
    whichever of the two rollouts draws them."""

    policy: Policy
    k_noise: jax.Array
    k_step: jax.Array
    block: int
    n_episodes: int
    stochastic_step: bool  # False: every step gets k_step itself (no keys drawn)

    def __call__(self, b):
        shape = (self.block, self.n_episodes)
        noise = self.policy.noise(jax.random.fold_in(self.k_noise, b), shape)
        if self.stochastic_step:
            step_keys = jax.random.split(jax.random.fold_in(self.k_step, b), shape)
        else:
            step_keys = jnp.broadcast_to(self.k_step, shape + self.k_step.shape)
        return noise, step_keys


def _until_all_done(theta, env, env_params, policy: Policy, obs0, state0, horizon: int,
                    block: int, block_draws: _BlockDraws) -> Trajectory:
    """The masked rollout: blocks of `block` steps (a scan) in a while_loop that stops once every
    episode is done; an episode's steps after its end are masked (reward 0), its observation
    frozen and its env state parked at its reset state. Buffers [ceil(H / block) block, E]
    trimmed to H."""
    n_episodes = obs0.shape[0]
    n_blocks = -(-horizon // block)
    padded = n_blocks * block
    act_shape = () if policy.kind == "discrete" else (policy.action_dim,)
    act_dtype = jnp.int32 if policy.kind == "discrete" else jnp.float32
    bufs = Trajectory(
        obs=jnp.zeros((padded, n_episodes) + obs0.shape[1:], jnp.float32),
        actions=jnp.zeros((padded, n_episodes) + act_shape, act_dtype),
        rewards=jnp.zeros((padded, n_episodes), jnp.float32),
        mask=jnp.zeros((padded, n_episodes), jnp.bool_),
    )
    step = jax.vmap(env.step_env, in_axes=(0, 0, 0, None))
    params = policy.unravel(theta)  # once: the step slices no weights

    def one_step(carry, xs):
        obs, state, alive = carry
        t, z, k = xs
        alive = alive & (t < horizon)
        action = policy.act(policy.apply(params, obs), z)
        next_obs, next_state, reward, terminated, _ = step(k, state, action, env_params)
        reward = jnp.where(alive, reward.astype(jnp.float32), 0.0)
        out = Trajectory(obs=obs, actions=action, rewards=reward, mask=alive)
        new_alive = alive & ~terminated

        def keep(new, old):
            sel = new_alive.reshape(new_alive.shape + (1,) * (new.ndim - 1))
            return jnp.where(sel, new, old)

        # A finished episode's state is parked at its reset state, not frozen at its last one: its
        # further steps are thrown away, and from the reset state they are cheap for contact
        # physics (a lander resting on the ground is the dearest state to step).
        state = jax.tree.map(keep, next_state, state0)
        obs = keep(next_obs.astype(jnp.float32), obs)
        return (obs, state, new_alive), out

    def cond(carry):
        b, _, _, alive, _ = carry
        return (b < n_blocks) & jnp.any(alive)

    def body(carry):
        b, obs, state, alive, bufs = carry
        t0 = b * block
        noise, step_keys = block_draws(b)
        xs = (t0 + jnp.arange(block), noise, step_keys)
        (obs, state, alive), out = jax.lax.scan(one_step, (obs, state, alive), xs)
        bufs = jax.tree.map(
            lambda buf, o: jax.lax.dynamic_update_slice_in_dim(buf, o, t0, axis=0), bufs, out
        )
        return b + 1, obs, state, alive, bufs

    alive0 = jnp.ones((n_episodes,), jnp.bool_)
    _, _, _, _, bufs = jax.lax.while_loop(cond, body, (jnp.int32(0), obs0, state0, alive0, bufs))
    return jax.tree.map(lambda x: x[:horizon], bufs)


def _full_horizon(theta, env, env_params, policy: Policy, obs0, state0, horizon: int,
                  block: int, block_draws: _BlockDraws) -> Trajectory:
    """The rollout of an env that never terminates: every episode runs the full horizon, one
    scan of `horizon` steps, nothing masked or frozen. All blocks' draws at once (the values of
    the masked rollout's per-block draws), trimmed to the horizon; `terminated` is not read."""
    n_episodes = obs0.shape[0]
    n_blocks = -(-horizon // block)
    step = jax.vmap(env.step_env, in_axes=(0, 0, 0, None))
    params = policy.unravel(theta)
    noise, step_keys = jax.vmap(block_draws)(jnp.arange(n_blocks))
    noise, step_keys = jax.tree.map(
        lambda x: x.reshape((n_blocks * block,) + x.shape[2:])[:horizon], (noise, step_keys)
    )

    def plain_step(carry, xs):
        obs, state = carry
        z, k = xs
        action = policy.act(policy.apply(params, obs), z)
        next_obs, state, reward, _, _ = step(k, state, action, env_params)
        out = (obs, action, reward.astype(jnp.float32))
        return (next_obs.astype(jnp.float32), state), out

    _, (obs, actions, rewards) = jax.lax.scan(plain_step, (obs0, state0), (noise, step_keys))
    return Trajectory(obs=obs, actions=actions, rewards=rewards,
                      mask=jnp.ones((horizon, n_episodes), jnp.bool_))
