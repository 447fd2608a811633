"""Certificates of a PB-LRL run's distributions (docs/GUARANTEES.md has the argument).

Let window k be the last closed window of N tasks, P_k the default policy that generated its
costs, P0_k the prior fixed before it, and P_{k+1} the default policy that the meta update
learned from it (the one a user deploys next). Per seed:

(1) The posterior certificate, for P_{k+1} (data-dependent: PAC-Bayes is what covers it):
    window k's N tasks are re-created from their keys (`loop.task_keys`); on each, L fresh
    theta ~ P_{k+1} with fresh episode keys (`POSTERIOR_STREAM`, independent of training and of
    the held-out tasks) run the `cost_episodes` zero-shot episodes. The N L costs are independent
    [0, 1] variables given the tasks, with mean C_S(P_{k+1}) (the window's empirical cost of the
    distribution), so Hoeffding's bound in kl form gives, with probability >= 1 - delta',
        C_S <= S := kl^-1(c_L, ln(1 / delta') / (N L)),
    and Maurer's PAC-Bayes-kl bound (prior P0_k fixed before the window's tasks), with
    probability >= 1 - delta, simultaneously for every distribution,
        C_D(P_{k+1}) <= B := kl^-1(S, (KL(P_{k+1} || P0_k) + ln(2 sqrt(N) / delta)) / N),
    both together with probability >= 1 - delta - delta' (we take delta' = delta). In the user's
    units: the expected zero-shot (cost) return of P_{k+1} on a new task is >= lo + (1 - B)(hi - lo).
    Held out: M fresh tasks (`HELDOUT_STREAM`), one theta ~ P_{k+1} each: their mean cost and its
    own test-set bound kl^-1(mean, ln(1 / delta) / M).
(2) For P_k, fixed before window k, the window is a test set: kl^-1(c_hat_k, ln(1 / delta) / N)
    (`test_bound_pk`). Beside it, the training-time PAC-Bayes window bound in both forms (eq. 5,
    `bound_sqrt`, and kl-inverse, `bound_klinv`), the kl-inverse one with the Monte-Carlo mean
    cost replaced by its sample-convergence upper end (`bound_klinv_mc`, probability
    1 - 2 delta), and P_k's held-out cost on the same M tasks.
A bound >= `VACUOUS` (or >= the initial policy's cost, when it is given) says nothing and is
marked `vacuous`. Each statement holds for one window at its own confidence; K windows read
together need delta / K each (`pblrl certify --all --union`).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from pblrl_jax import bounds
from pblrl_jax.costs import clipped_fraction, trajectory_costs
from pblrl_jax.distributions import kl, sample
from pblrl_jax.loop import Trainer, seed_key, task_keys
from pblrl_jax.rollout import rollout

HELDOUT_STREAM = 0x7FFF_FFFF
POSTERIOR_STREAM = 0x7FFF_FFFE
VACUOUS = 0.99
_kl_inverse = jax.jit(bounds.kl_inverse)
_kl_inverse_bound = jax.jit(bounds.kl_inverse_bound)
FIELDS = (
    "seed", "tasks_trained", "window_tasks", "window_start", "window_cost", "kl", "bound_sqrt",
    "bound_klinv", "bound_klinv_mc", "test_bound_pk", "heldout_tasks", "heldout_cost",
    "heldout_cost_std", "heldout_test_bound", "heldout_below_bound_klinv",
    "heldout_below_bound_klinv_mc", "delta",
    "posterior_samples_per_task", "posterior_window_cost", "posterior_sample_bound",
    "posterior_kl", "posterior_bound", "posterior_confidence", "posterior_return_guarantee",
    "posterior_heldout_cost", "posterior_heldout_test_bound", "posterior_heldout_return",
    "posterior_heldout_below", "clipped_step_fraction", "initial_cost", "vacuous",
    "window_task_params", "statement",
)


def initial_cost(metrics: dict):
    """f32[S]: the initial policy's mean cost, its first window's (`window_cost` at the first
    meta update), from a run's metrics [S, T]; None when they do not reach a meta update."""
    if "is_meta" not in metrics:
        return None
    meta = np.asarray(metrics["is_meta"])
    if not meta.any(axis=1).all():
        return None
    first = np.argmax(meta, axis=1)  # each seed's own first meta update
    v = np.asarray(metrics["window_cost"])[np.arange(meta.shape[0]), first]
    return v if np.all(np.isfinite(v)) else None


def _check(trainer: Trainer, n_tasks, delta, samples_per_task):
    c = trainer.config
    if c.method != "pblrl":
        raise ValueError(f"certify needs a PB-LRL run; this run's method is {c.method!r}")
    if isinstance(n_tasks, bool) or not isinstance(n_tasks, int) or n_tasks < 1:
        raise ValueError(f"--tasks={n_tasks!r} must be an integer >= 1")
    if (isinstance(samples_per_task, bool) or not isinstance(samples_per_task, int)
            or samples_per_task < 1):
        raise ValueError(f"--samples={samples_per_task!r} must be an integer >= 1")
    delta = c.delta if delta is None else delta
    if not (isinstance(delta, (int, float)) and 0 < delta < 1):
        raise ValueError(f"--delta={delta!r} must satisfy 0 < delta < 1")
    return float(delta)


def certify(trainer: Trainer, state, n_tasks: int = 1000, delta: float | None = None,
            seed_ids=None, batch: int = 100, samples_per_task: int = 10,
            initial_cost=None) -> list[dict]:
    """One certificate dict per seed (keys `FIELDS`) for a PB-LRL `LoopState` [S].

    Args:
      trainer: `make_train(config)` of the run.
      state: the run's LoopState (leading axis S), after at least one meta update.
      n_tasks: M held-out tasks per seed.
      delta: confidence of each bound (default: the run's delta).
      seed_ids: i32[S] seed ids of the state (default 0..S-1).
      batch: held-out tasks evaluated together (vmapped).
      samples_per_task: L, fresh theta ~ P_{k+1} per window task for the posterior certificate.
      initial_cost: f32[S] (optional) the initial policy's mean cost, e.g. its first window's;
        a bound at or above it is marked vacuous too.
    """
    delta = _check(trainer, n_tasks, delta, samples_per_task)
    fam = trainer.family
    n_seeds = state.task_index.shape[0]
    seed_ids = np.arange(n_seeds) if seed_ids is None else np.asarray(seed_ids)
    ms = state.method
    lw = ms.last_window
    n_win = np.asarray(lw.n)
    if float(np.min(n_win)) < 1:
        raise ValueError("no meta update has happened yet: nothing to certify")
    if len(set(n_win.tolist())) != 1:
        # Adaptive N: seeds whose last windows differ in length are certified in groups of
        # equal length (one compiled program per length), then put back in seed order.
        init = None if initial_cost is None else np.asarray(initial_cost)
        out = [None] * n_seeds
        for length in sorted(set(n_win.tolist())):
            idx = np.nonzero(n_win == length)[0]
            part = certify(trainer, jax.tree.map(lambda x: x[idx], state), n_tasks, delta,
                           seed_ids[idx], batch, samples_per_task,
                           None if init is None else init[idx])
            for i, cert in zip(idx, part):
                out[i] = cert
        return out
    n = int(n_win[0])
    # Window k ends where the current (open) window began.
    starts = np.asarray(state.task_index) - np.asarray(ms.window.count).astype(np.int64) - n
    lo, hi = fam.return_bounds
    L = samples_per_task
    run_heldout, run_posterior = _programs(trainer, n, n_tasks, min(batch, n_tasks), L)
    h_pk, h_post = map(np.asarray, run_heldout(jnp.asarray(seed_ids), lw.dist, ms.dist))
    post = run_posterior(jnp.asarray(seed_ids), state.key, jnp.asarray(starts, jnp.int32),
                         ms.dist)
    post_costs, post_clipped, task_params = map(np.asarray, post)
    kl_k = np.asarray(jax.vmap(kl)(lw.dist, lw.prior))
    kl_post = np.asarray(jax.vmap(kl)(ms.dist, lw.prior))

    def klinv(q, rhs):
        return float(_kl_inverse(jnp.float32(q), jnp.float32(rhs)))

    out = []
    for i in range(n_seeds):
        wc, d = float(lw.cost[i]), delta
        # The training-time window bound, with the loop's own arithmetic (bounds.py).
        b_sqrt = float(bounds.sqrt_bound(wc, kl_k[i], n, d))
        b_klinv = float(_kl_inverse_bound(wc, kl_k[i], n, d))
        b_mc = float(_kl_inverse_bound(klinv(wc, math.log(2.0 / d) / n), kl_k[i], n, d))
        c_l = float(post_costs[i].mean())
        s_bound = klinv(c_l, math.log(1.0 / d) / (n * L))
        b_post = klinv(s_bound, (float(kl_post[i]) + math.log(2.0 * math.sqrt(n) / d)) / n)
        hp, hq = float(h_pk[i].mean()), float(h_post[i].mean())
        init = None if initial_cost is None else float(np.asarray(initial_cost)[i])
        vacuous = bool(b_post >= VACUOUS or (init is not None and b_post >= init))
        guarantee = lo + (1.0 - b_post) * (hi - lo)
        conf = 1.0 - 2.0 * d
        statement = (
            f"With probability >= {conf:g} (over the window's tasks and the certificate's "
            f"episodes), the distribution learned at task {int(starts[i]) + n} has expected "
            f"zero-shot cost <= {b_post:.4f} on a new task, i.e. expected return >= "
            f"{guarantee:.4g} (cost range {lo:g}..{hi:g})"
            + ("; VACUOUS: this says nothing useful" if vacuous else ""))
        out.append(dict(
            seed=int(seed_ids[i]), tasks_trained=int(state.task_index[i]), window_tasks=n,
            window_start=int(starts[i]), window_cost=wc, kl=float(kl_k[i]), bound_sqrt=b_sqrt,
            bound_klinv=b_klinv, bound_klinv_mc=b_mc,
            test_bound_pk=klinv(wc, math.log(1.0 / d) / n),
            heldout_tasks=n_tasks, heldout_cost=hp, heldout_cost_std=float(h_pk[i].std()),
            heldout_test_bound=klinv(hp, math.log(1.0 / d) / n_tasks),
            heldout_below_bound_klinv=bool(hp < b_klinv),
            heldout_below_bound_klinv_mc=bool(hp < b_mc), delta=d,
            posterior_samples_per_task=L, posterior_window_cost=c_l,
            posterior_sample_bound=s_bound, posterior_kl=float(kl_post[i]),
            posterior_bound=b_post, posterior_confidence=conf,
            posterior_return_guarantee=float(guarantee),
            posterior_heldout_cost=hq,
            posterior_heldout_test_bound=klinv(hq, math.log(1.0 / d) / n_tasks),
            posterior_heldout_return=float(lo + (1.0 - hq) * (hi - lo)),
            posterior_heldout_below=bool(hq < b_post),
            clipped_step_fraction=float(post_clipped[i].mean()), initial_cost=init,
            vacuous=vacuous, window_task_params=task_params[i].tolist(), statement=statement,
        ))
    return out


@functools.lru_cache(maxsize=16)
def _programs(trainer: Trainer, n: int, n_tasks: int, batch: int, L: int):
    """The jitted held-out and posterior evaluations (cached: one compile per shape)."""
    c = trainer.config
    fam, policy = trainer.family, trainer.context.policy

    def episodes(key, dist, params):
        """(mean cost of `cost_episodes` episodes of one theta ~ dist, fraction of steps
        clipped)."""
        k_theta, k_roll = jax.random.split(key)
        theta, _ = sample(k_theta, dist)
        traj = rollout(k_roll, theta, fam.env, params, policy, c.cost_episodes, c.horizon)
        return jnp.mean(trajectory_costs(traj, fam)), clipped_fraction(traj, fam)

    n_batches = -(-n_tasks // batch)

    def heldout(seed_id, dist):
        key = jax.random.fold_in(seed_key(c.seed, seed_id), HELDOUT_STREAM)

        def one(k):
            k_task, k_ep = jax.random.split(k)
            return episodes(k_ep, dist, fam.sample_params(k_task))[0]

        keys = jax.random.split(key, n_batches * batch).reshape(n_batches, batch, -1)
        return jax.lax.map(jax.vmap(one), keys).reshape(-1)[:n_tasks]

    def posterior(seed_id, loop_key, start, dist):
        """Window k's tasks re-created, L fresh thetas of `dist` on each: costs [N, L]."""
        root = jax.random.fold_in(seed_key(c.seed, seed_id), POSTERIOR_STREAM)

        def one_task(t):
            params = fam.sample_params(task_keys(loop_key, t)[0])
            costs, clipped = jax.vmap(lambda k: episodes(k, dist, params))(
                jax.random.split(jax.random.fold_in(root, t), L))
            return costs, clipped, fam.task_param(params)

        return jax.lax.map(one_task, start + jnp.arange(n))

    run_heldout = jax.jit(jax.vmap(lambda sid, d_k, d_k1: (heldout(sid, d_k),
                                                           heldout(sid, d_k1))))
    return run_heldout, jax.jit(jax.vmap(posterior))
