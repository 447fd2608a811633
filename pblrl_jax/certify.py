"""Held-out certificates: does the PAC-Bayes bound of the last window hold on fresh tasks?

For each seed of a PB-LRL run (finished or checkpointed), with P_k the default policy that
generated the last closed window's costs and P0_k the prior fixed before that window:

(a) the window's bound in both forms, eq. 5 and kl-inverse, on the recorded mean cost;
    plus `bound_klinv_mc`, which also accounts for the training cost being a Monte-Carlo
    estimate: each task contributed one theta ~ P_k and `cost_episodes` episodes, an unbiased
    [0, 1] estimate of C(P_k; M_i), independent across tasks, so by the sample-convergence bound
    (Langford and Caruana 2002) C_S(P_k) <= kl^-1(c_hat, ln(2 / delta') / N) with probability
    1 - delta'; that value replaces the mean cost in the kl-inverse bound, which then holds
    with probability 1 - delta - delta' (we take delta' = delta).
(b) M fresh held-out tasks from the task distribution, with keys independent of training
    (`fold_in(seed key, HELDOUT_STREAM)`), one theta ~ P_k each and `cost_episodes` zero-shot
    episodes: their mean cost, and its own test-set bound kl^-1(mean, ln(1 / delta) / M)
    (an upper confidence bound on the true cost of P_k).
(c) whether the held-out mean cost lies below the window's kl-inverse bound (and below the
    Monte-Carlo-corrected one).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from pblrl_jax import bounds
from pblrl_jax.costs import episode_costs
from pblrl_jax.distributions import kl, sample
from pblrl_jax.loop import Trainer
from pblrl_jax.rollout import rollout

HELDOUT_STREAM = 0x7FFF_FFFF
FIELDS = (
    "seed", "tasks_trained", "window_tasks", "window_cost", "kl", "bound_sqrt", "bound_klinv",
    "bound_klinv_mc", "heldout_tasks", "heldout_cost", "heldout_cost_std", "heldout_test_bound",
    "heldout_below_bound_klinv", "heldout_below_bound_klinv_mc", "delta",
)


def certify(trainer: Trainer, state, n_tasks: int = 1000, delta: float | None = None,
            seed_ids=None, batch: int = 100) -> list[dict]:
    """One certificate dict per seed (keys `FIELDS`) for a PB-LRL `LoopState` [S].

    Args:
      trainer: `make_train(config)` of the run.
      state: the run's LoopState (leading axis S).
      n_tasks: M held-out tasks per seed.
      delta: confidence (default: the run's delta).
      seed_ids: i32[S] seed ids of the state (default 0..S-1).
      batch: held-out tasks evaluated together (vmapped).
    """
    c = trainer.config
    if c.method != "pblrl":
        raise ValueError(f"certify needs a PB-LRL run; this run's method is {c.method!r}")
    if not isinstance(n_tasks, int) or n_tasks < 1:
        raise ValueError(f"--tasks={n_tasks!r} must be an integer >= 1")
    delta = c.delta if delta is None else delta
    if not 0 < delta < 1:
        raise ValueError(f"--delta={delta!r} must satisfy 0 < delta < 1")
    fam, policy = trainer.family, trainer.context.policy
    n_seeds = state.task_index.shape[0]
    seed_ids = np.arange(n_seeds) if seed_ids is None else np.asarray(seed_ids)
    lw = state.method.last_window
    if float(np.min(np.asarray(lw.n))) < 1:
        raise ValueError("no meta update has happened yet: nothing to certify")

    batch = min(batch, n_tasks)
    n_batches = -(-n_tasks // batch)

    def heldout_costs(seed_id, dist):
        root = jax.random.fold_in(jax.random.PRNGKey(c.seed), seed_id)
        key = jax.random.fold_in(root, HELDOUT_STREAM)

        def one(k):
            k_task, k_theta, k_roll = jax.random.split(k, 3)
            params = fam.sample_params(k_task)
            theta, _ = sample(k_theta, dist)
            traj = rollout(k_roll, theta, fam.env, params, policy, c.cost_episodes, c.horizon)
            return jnp.mean(episode_costs(traj.returns, fam.return_bounds))

        keys = jax.random.split(key, n_batches * batch).reshape(n_batches, batch, -1)
        return jax.lax.map(jax.vmap(one), keys).reshape(-1)[:n_tasks]

    costs = np.asarray(jax.jit(jax.vmap(heldout_costs))(jnp.asarray(seed_ids), lw.dist))
    kl_div = np.asarray(jax.vmap(kl)(lw.dist, lw.prior))
    out = []
    for i in range(n_seeds):
        n = float(lw.n[i])
        wc = float(lw.cost[i])
        d = float(delta)
        b_sqrt = float(bounds.sqrt_bound(wc, kl_div[i], n, d))
        b_klinv = float(bounds.kl_inverse_bound(wc, kl_div[i], n, d))
        c_mc = float(bounds.kl_inverse(wc, np.log(2.0 / d) / n))
        b_mc = float(bounds.kl_inverse_bound(c_mc, kl_div[i], n, d))
        h = float(costs[i].mean())
        test = float(bounds.kl_inverse(h, np.log(1.0 / d) / n_tasks))
        out.append(dict(
            seed=int(seed_ids[i]), tasks_trained=int(state.task_index[i]), window_tasks=int(n),
            window_cost=wc, kl=float(kl_div[i]), bound_sqrt=b_sqrt, bound_klinv=b_klinv,
            bound_klinv_mc=b_mc, heldout_tasks=n_tasks, heldout_cost=h,
            heldout_cost_std=float(costs[i].std()), heldout_test_bound=test,
            heldout_below_bound_klinv=bool(h < b_klinv), heldout_below_bound_klinv_mc=bool(h < b_mc),
            delta=d,
        ))
    return out
