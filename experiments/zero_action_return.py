"""The zero action's return on a task family: the "stand still" reference in a family's own
return units, for reading a learning curve (docs/results_locomotion.md).

Draws TASKS tasks from the family (key 0), runs one episode of the all-zeros action on each
(the family's own reset and step, so its reward, clipping aside, and its horizon), and prints
the mean and the standard deviation over tasks of the episode return, with the standard error
of the mean:

    python experiments/zero_action_return.py halfcheetah-vel --backend mujoco
    python experiments/zero_action_return.py halfcheetah-dir --backend mujoco --tasks 200
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

import envs


def zero_action_returns(family: str, tasks: int, horizon: int, **kwargs) -> np.ndarray:
    """f64[tasks]: the return of one zero-action episode on each of `tasks` drawn tasks."""
    fam = envs.make(family, max_steps=horizon, **kwargs)
    env = fam.env
    keys = jax.random.split(jax.random.PRNGKey(0), tasks)
    params = jax.vmap(fam.sample_params)(keys)

    def episode(key, p):
        _, state = env.reset_env(key, p)
        zeros = jnp.zeros(env.action_space(p).shape, jnp.float32)

        def step(carry, _):
            state, ret, alive = carry
            _, state, r, done, _ = env.step_env(key, state, zeros, p)
            return (state, ret + alive * r, alive * (1.0 - done)), None

        (_, ret, _), _ = jax.lax.scan(step, (state, 0.0, 1.0), None, horizon)
        return ret

    return np.asarray(jax.jit(jax.vmap(episode))(keys, params), np.float64)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("family", help="a task family name, e.g. halfcheetah-vel")
    ap.add_argument("--tasks", type=int, default=64, help="tasks drawn (default 64)")
    ap.add_argument("--horizon", type=int, default=200, help="episode length (default 200)")
    ap.add_argument("--backend", help="the family's backend option (e.g. mujoco, mjx)")
    a = ap.parse_args()
    if a.tasks < 2:
        raise SystemExit(f"--tasks {a.tasks} is invalid: allowed an integer >= 2")
    kw = {"backend": a.backend} if a.backend else {}
    r = zero_action_returns(a.family, a.tasks, a.horizon, **kw)
    print(f"{a.family}: zero-action return over {a.tasks} tasks (horizon {a.horizon}): "
          f"mean {r.mean():.1f} (standard error {r.std(ddof=1) / np.sqrt(len(r)):.1f}), "
          f"std over tasks {r.std(ddof=1):.1f}")


if __name__ == "__main__":
    main()
