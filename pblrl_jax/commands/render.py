"""`pblrl render`: restore a run's checkpoint, take one seed's learned policy (the mean of its
distribution P, or a theta drawn from it), roll one episode on a task and write it as a video.

The task is task T of the seed's own stream (`loop.task_keys`, as `pblrl certify` re-creates a
window's tasks: T < tasks done is a task the run trained on) or, by default, a fresh task drawn
from the family (the render stream `RENDER_STREAM`, independent of training and of certify's
held-out tasks). `--key K` varies the fresh task, the sampled theta and the episode's noise.
"""

from __future__ import annotations


import os
import sys
from typing import Optional

import jax
import numpy as np

from pblrl_jax.commands import flags
from pblrl_jax.runs.errors import ConfigError


RENDER_STREAM = 0x7FFF_FFFC  # beside certify's HELDOUT / POSTERIOR / SPAN streams
THETAS = ("mean", "sample")


def parse_task(text: str):
    """--task: "new" (a fresh task) or an integer T >= 0 (task T of the seed's stream)."""
    if text == "new":
        return "new"
    try:
        t = int(text)
    except ValueError:
        t = -1
    if t < 0:
        raise ConfigError(f"--task={text!r} is invalid: allowed new or an integer >= 0 (a task "
                          "index of the run's task stream)")
    return t


def _positive(name: str, v: Optional[int]) -> None:
    if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
        raise ConfigError(f"--{name}={v!r} is invalid: allowed an integer >= 1")


def policy_theta(method_state, how: str, key: jax.Array, method: str) -> jax.Array:
    """f32[d]: the seed's learned policy: its distribution's mean ("mean") or a draw from it
    ("sample"); MAML's point phi (mean only). ConfigError for a state with neither."""
    from pblrl_jax.core.distributions import DiagGaussian, sample

    dist = getattr(method_state, "dist", None)
    if isinstance(dist, DiagGaussian):
        return dist.mu if how == "mean" else sample(key, dist)[0]
    phi = getattr(method_state, "phi", None)
    if phi is not None:
        if how != "mean":
            raise ConfigError(f"--theta={how}: a {method} run learns a point (phi), not a "
                              "distribution: use --theta mean")
        return phi
    raise ConfigError(f"a {method!r} run has no policy distribution or point to render")


def render_dir(run_dir: str, out: str, seed: int = 0, task="new", theta: str = "mean",
               horizon: Optional[int] = None, frames: Optional[int] = None,
               fps: Optional[float] = None, step: Optional[int] = None, key: int = 0) -> dict:
    """Writes one episode of `run_dir`'s seed `seed` to `out` (.gif or .mp4); returns what was
    written (path, frames, size, episode steps and return, the task, how it was drawn).

    Args:
      task: "new" or an integer >= 0 (`parse_task`).
      theta: "mean" or "sample".
      horizon: the episode's step cap (default the run's horizon).
      frames: the most frames written, evenly spaced over the episode (default every step).
      fps: frames per second (default the env's real time).
      step: the checkpoint (tasks done; default the latest).
      key: varies the fresh task, the sampled theta and the episode's noise.
    """
    from pblrl_jax.viz import frames as drawing
    from pblrl_jax.viz import render
    from pblrl_jax.runs.start import load_checkpoint
    from pblrl_jax.core.loop import seed_key, task_keys

    # Every argument is checked before the (slow) restore.
    render.check_out(out)
    if theta not in THETAS:
        raise ConfigError(f"--theta={theta!r} is invalid: allowed one of {list(THETAS)}")
    task = parse_task(str(task))
    _positive("horizon", horizon)
    _positive("frames", frames)
    if fps is not None and not (isinstance(fps, (int, float)) and 0 < fps <= 100):
        raise ConfigError(f"--fps={fps!r} is invalid: allowed a number in (0, 100]")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"--seed={seed!r} is invalid: allowed an integer >= 0")
    if isinstance(key, bool) or not isinstance(key, int) or key < 0:
        raise ConfigError(f"--key={key!r} is invalid: allowed an integer >= 0")

    spec, trainer, state, done = load_checkpoint(run_dir, step)
    cfg = trainer.config
    if seed >= spec.seeds:
        raise ConfigError(f"--seed={seed} is invalid: the run has seeds 0..{spec.seeds - 1}")
    fam, policy = trainer.family, trainer.context.policy
    mine = jax.tree.map(lambda x: x[seed], state)
    root = jax.random.fold_in(jax.random.fold_in(seed_key(cfg.seed, seed), RENDER_STREAM), key)
    k_task, k_theta, k_episode = jax.random.split(root, 3)
    th = policy_theta(mine.method, theta, k_theta, cfg.method)
    k = task_keys(mine.key, task)[0] if task != "new" else k_task
    params = fam.sample_params(k)
    task_value = float(fam.task_param(params))
    where = "new task" if task == "new" else f"task {task}"
    title = (f"{fam.name} seed {seed} {where} ({task_value:.3g})"
             + (" sampled theta" if theta == "sample" else ""))
    ep = render.episode(k_episode, th, fam, params, policy, horizon or cfg.horizon, title)
    drawn = drawing.draw(ep)
    idx = render.pick_frames(ep.n, frames)
    pictures = drawn.frames[idx]
    rate = float(fps) if fps is not None else min(drawn.fps, 50.0)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    render.write_video(out, pictures, rate)
    return {
        "out": out, "frames": int(len(idx)), "height": int(pictures.shape[1]),
        "width": int(pictures.shape[2]), "fps": rate, "episode_steps": ep.n - 1,
        "episode_return": float(ep.returns[-1]), "seed": seed, "task": task,
        "task_param": task_value, "theta": theta, "tasks_done": done, "drawn_with": drawn.how,
    }


def format_result(r: dict) -> str:
    where = "a new task" if r["task"] == "new" else f"task {r['task']}"
    return (f"{r['out']}: {r['frames']} frames {r['width']}x{r['height']} at {r['fps']:g} fps; "
            f"seed {r['seed']} ({r['theta']} theta, checkpoint at {r['tasks_done']} tasks) on "
            f"{where} (task parameter {r['task_param']:.4g}): {r['episode_steps']} steps, "
            f"return {r['episode_return']:.4g}; drawn with {r['drawn_with']}")


RENDER_EPILOG = """\
examples:
  pblrl render runs/default --out default.gif                  # seed 0, mean theta, a new task
  pblrl render runs/default --seed 2 --task 199 --out t199.gif # the last task seed 2 trained on
  pblrl render runs/fig4/pblrl --theta sample --key 3 --frames 100 --out lander.gif
  pblrl render runs/fig5/pblrl --horizon 100 --out swimmer.gif # MUJOCO_GL=egl unless set

A MAML run renders its meta-parameters phi (--theta mean); single_task its P_init.
"""


def register(sub, fmt) -> None:
    """`pblrl render`'s flags."""
    rd = sub.add_parser("render", help="a video of one episode of a run's learned policy",
                        description="Restore a run's checkpoint, take one seed's learned policy "
                                    "(the mean of its distribution, or a theta drawn from it), "
                                    "roll one episode on a task of the run's stream or a fresh "
                                    "one, and write it as a GIF (or MP4 where an ffmpeg writer "
                                    "is installed). CartPole and LunarLander are drawn in 2-D, "
                                    "Swimmer with MuJoCo's renderer (a 2-D projection without "
                                    "OpenGL), other families as a plot of the observation.",
                        epilog=RENDER_EPILOG, formatter_class=fmt)
    rd.add_argument("dir", metavar="DIR", help="a run directory with checkpoints")
    rd.add_argument("--out", required=True, metavar="FILE.gif|FILE.mp4", help="the video file")
    rd.add_argument("--seed", type=int, default=0, metavar="S", help="seed (default %(default)s)")
    rd.add_argument("--task", default="new", metavar="T|new",
                    help="task T of the seed's task stream (T < tasks done: one it trained on), "
                         "or new: a fresh task from the family (default)")
    rd.add_argument("--theta", choices=("mean", "sample"), default="mean",
                    help="the distribution's mean (default) or a theta drawn from it")
    rd.add_argument("--horizon", type=int, metavar="H",
                    help="episode steps at most (default the run's horizon)")
    rd.add_argument("--frames", type=int, metavar="F",
                    help="frames at most, evenly spaced over the episode (default every step)")
    rd.add_argument("--fps", type=float, metavar="R",
                    help="frames per second (default the env's real time, at most 50)")
    rd.add_argument("--step", type=int, metavar="TASKS", help="checkpoint (default latest)")
    rd.add_argument("--key", type=int, default=0, metavar="K",
                    help="varies the fresh task, the sampled theta and the episode's noise")
    rd.add_argument("--json", action="store_true", help="print what was written as JSON")
    rd.add_argument("--cache-dir", metavar="DIR", help="persistent JAX compilation cache")
    rd.set_defaults(main=main)


def main(a) -> int:
    # MuJoCo picks its OpenGL platform when it is imported: an offscreen one (EGL) unless the
    # user chose (osmesa, glfw); without a working one Swimmer falls back to a 2-D drawing.
    if sys.platform.startswith("linux"):  # "egl" is not a valid value elsewhere
        os.environ.setdefault("MUJOCO_GL", "egl")
    from pblrl_jax.runs import console, rundir

    flags.start_jax(a)
    r = render_dir(a.dir, a.out, seed=a.seed, task=a.task, theta=a.theta,
                          horizon=a.horizon, frames=a.frames, fps=a.fps, step=a.step, key=a.key)
    console.result(rundir.to_json(r) if a.json else format_result(r))
    return 0
