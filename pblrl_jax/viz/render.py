"""One episode of a policy theta on one task, recorded state by state, and written as a video
(`pblrl render`, `pblrl_jax/commands/render.py`; the pictures are `pblrl_jax/viz/frames.py`'s).

The episode runs the env's `reset_env` / `step_env` and the policy's `head` / `act` with its own
noise, as the loop's zero-shot episodes do (`pblrl_jax.core.rollout`), but keeps every env state, and
stops at the first termination (the horizon truncates).
"""

from __future__ import annotations

import functools
import importlib.util
import os

import jax
import jax.numpy as jnp
import numpy as np

from pblrl_jax.runs.errors import ConfigError
from pblrl_jax.viz.frames import Episode

FORMATS = (".gif", ".mp4")


@functools.partial(jax.jit, static_argnames=("env", "policy", "horizon"))
def play(key: jax.Array, theta: jax.Array, env, params, policy, horizon: int):
    """One episode of at most `horizon` steps of the policy `theta: f32[d]`.

    Returns (states, obs: f32[H + 1, o], rewards: f32[H], alive: bool[H]): the env states
    (leaves [H + 1, ...]: the reset state, then the state after each step), their observations,
    each step's reward and whether the episode was still running at that step (its last step
    included). Steps after the end repeat the final state with reward 0.
    """
    k_reset, k_noise, k_step = jax.random.split(key, 3)
    obs0, state0 = env.reset_env(k_reset, params)
    obs0 = obs0.astype(jnp.float32)
    noise = policy.noise(k_noise, (horizon,))
    step_keys = jax.random.split(k_step, horizon)

    def one(carry, xs):
        obs, state, alive = carry
        z, k = xs
        action = policy.act(policy.head(theta, obs), z)
        next_obs, next_state, reward, terminated, _ = env.step_env(k, state, action, params)
        # Frozen after the end, so no garbage (NaN) follows the last real state.
        state = jax.tree.map(lambda new, old: jnp.where(alive, new, old), next_state, state)
        obs = jnp.where(alive, next_obs.astype(jnp.float32), obs)
        reward = jnp.where(alive, reward.astype(jnp.float32), 0.0)
        return (obs, state, alive & ~terminated), (state, obs, reward, alive)

    _, (states, obs, rewards, alive) = jax.lax.scan(
        one, (obs0, state0, jnp.bool_(True)), (noise, step_keys))
    states = jax.tree.map(lambda s0, s: jnp.concatenate([jnp.asarray(s0)[None], s]), state0,
                          states)
    return states, jnp.concatenate([obs0[None], obs]), rewards, alive


def episode(key: jax.Array, theta: jax.Array, family, params, policy, horizon: int,
            title: str) -> Episode:
    """`play` on the host, cut at the episode's end: n = 1 + steps frames."""
    states, obs, rewards, alive = jax.device_get(
        play(key, theta, family.env, params, policy, horizon))
    n = 1 + int(np.sum(alive))
    returns = np.concatenate([[0.0], np.cumsum(rewards)])[:n]
    states = jax.tree.map(lambda x: np.asarray(x)[:n], states)
    return Episode(env=family.env, params=jax.device_get(params), states=states,
                   obs=np.asarray(obs)[:n], returns=returns.astype(np.float32), title=title)


def pick_frames(n: int, most: int | None) -> np.ndarray:
    """i64[min(n, most)]: evenly spaced frame indices from 0 to n - 1 (all of them if `most`
    is None or >= n), so a capped video still spans the whole episode."""
    if most is None or most >= n:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, most)).astype(np.int64))


def mp4_writer() -> str | None:
    """The installed backend imageio writes .mp4 with ("pyav" or "ffmpeg"), or None."""
    if importlib.util.find_spec("av") is not None:
        return "pyav"
    if importlib.util.find_spec("imageio_ffmpeg") is not None:
        return "ffmpeg"
    return None


def check_out(path: str) -> str:
    """The video format of `path` (".gif" or ".mp4"), or ConfigError: an unknown extension,
    or .mp4 without a writer."""
    ext = os.path.splitext(path)[1].lower()
    if ext not in FORMATS:
        raise ConfigError(f"--out={path!r} is invalid: allowed a file ending in "
                          f"{' or '.join(FORMATS)}")
    if ext == ".mp4" and mp4_writer() is None:
        raise ConfigError(f"--out={path!r}: writing .mp4 needs an ffmpeg writer for imageio "
                          "(pip install av, or imageio-ffmpeg), not installed here; write a "
                          ".gif instead")
    return ext


def write_video(path: str, frames: np.ndarray, fps: float) -> None:
    """Writes uint8[n, H, W, 3] frames to `path` (.gif: looping, via Pillow; .mp4: H.264)."""
    import imageio.v3 as iio

    ext = check_out(path)
    if ext == ".gif":
        # GIF frame times are whole centiseconds; 0 would mean "as fast as possible".
        duration = max(20, int(round(100.0 / fps)) * 10)
        iio.imwrite(path, frames, extension=".gif", duration=duration, loop=0)
    else:
        plugin = mp4_writer()
        kw = {"codec": "libx264", "fps": fps} if plugin == "pyav" else {"fps": fps}
        iio.imwrite(path, frames, plugin=plugin, **kw)
