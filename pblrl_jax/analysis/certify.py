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
    cost replaced by its sample-convergence upper end (`bound_klinv_mc`, which holds wherever
    `test_bound_pk` does), and P_k's held-out cost on the same M tasks.
(3) The span certificates of P_{k+1} (`span_certificates`): the last n tasks against the prior
    in force before them, for each n declared, the union paid over them.
A seed's `statement` states the span certificate where spans are certified and the posterior
certificate otherwise, fixed by the flags before any bound is computed (`budget.headline_of`):
never the smaller of the two. A bound >= `VACUOUS` (or >= the initial policy's cost, when it is
given) says nothing and is marked `vacuous`. What each statement costs, and how a file's add up:
`analysis.budget`; the sentences: `analysis.statements`; the jitted evaluations:
`analysis.programs`.
"""

from __future__ import annotations

import contextlib
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from pblrl_jax.analysis import budget, programs, statements
from pblrl_jax.analysis.budget import window_choices, window_lengths
from pblrl_jax.analysis.programs import (by_groups, check_groups, compile_ahead, compiled,
                                         group_count, span_program, span_seed_groups,
                                         window_programs)
from pblrl_jax.core import bounds
from pblrl_jax.core.distributions import kl
from pblrl_jax.core.loop import Trainer

VACUOUS = 0.99
_kl_inverse = jax.jit(bounds.kl_inverse)
_kl_inverse_bound = jax.jit(bounds.kl_inverse_bound)
# Eq. 5's float32 arithmetic as one compiled program, not six op-by-op dispatches (each of which
# compiles once per process). The KL stays op by op: compiled as one program, XLA's fused sum
# rounds differently (1.9e-5 relative on CartPole), and every bound that reads it would move.
_sqrt_bound = jax.jit(bounds.sqrt_bound)
_kl_rows = jax.vmap(kl)
# Names read from here: the streams (tests) and the jitted programs' former names
# (benchmarks/certify_parts.py).
HELDOUT_STREAM, POSTERIOR_STREAM, SPAN_STREAM = (programs.HELDOUT_STREAM,
                                                 programs.POSTERIOR_STREAM, programs.SPAN_STREAM)
_programs, _span_program = window_programs, span_program
FIELDS = (
    "seed", "tasks_trained", "window_tasks", "window_start", "window_cost", "kl", "bound_sqrt",
    "bound_klinv", "bound_klinv_mc", "test_bound_pk", "heldout_tasks", "heldout_cost",
    "heldout_cost_std", "heldout_cost_se", "heldout_test_bound", "heldout_below_bound_klinv",
    "heldout_below_bound_klinv_mc", "delta",
    "posterior_samples_per_task", "posterior_window_cost", "posterior_sample_bound",
    "posterior_kl", "posterior_bound", "posterior_confidence", "posterior_return_guarantee",
    "posterior_heldout_cost", "posterior_heldout_cost_se", "posterior_heldout_test_bound",
    "posterior_heldout_return", "posterior_heldout_below", "clipped_step_fraction",
    "return_guarantee_clipped", "initial_cost", "vacuous",
    "window_task_params", "window_choices", "statement", "statement_of", "statement_confidence",
)
SPAN_FIELDS = (
    "span_bound", "span_tasks", "span_start", "span_prior_start", "span_tasks_trained",
    "span_kl", "span_sample_cost",
    "span_sample_bound", "span_confidence", "span_delta", "span_samples_per_task",
    "span_episodes_per_sample", "span_candidates", "span_return_guarantee", "span_heldout_below",
    "span_vacuous", "span_clipped_step_fraction",
)
# Default span lengths, in windows: declared before any data is seen (docs/GUARANTEES.md).
SPAN_MULTIPLES = (1, 2, 5, 10, 20)
# Span sample convergence: L fresh thetas per span task, E zero-shot episodes each. Every theta
# is an independent [0, 1] sample given the tasks, whatever E is, so for a budget of L E
# episodes per task E = 1 gives the most samples (n L in Hoeffding's term): 50 x 1 costs 2.5x
# the episodes of the first release's 2 x cost_episodes(10) and has 25x its samples.
SPAN_SAMPLES = 50
SPAN_EPISODES = 1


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
    from pblrl_jax.core import methods

    cfg = trainer.config
    if not methods.get(cfg.method).has_bound:
        raise ValueError(f"certify needs a PB-LRL run; this run's method is {cfg.method!r}")
    if isinstance(n_tasks, bool) or not isinstance(n_tasks, int) or n_tasks < 1:
        raise ValueError(f"--tasks={n_tasks!r} must be an integer >= 1")
    if (isinstance(samples_per_task, bool) or not isinstance(samples_per_task, int)
            or samples_per_task < 1):
        raise ValueError(f"--samples={samples_per_task!r} must be an integer >= 1")
    delta = cfg.delta if delta is None else delta
    if not (isinstance(delta, (int, float)) and 0 < delta < 1):
        raise ValueError(f"--delta={delta!r} must satisfy 0 < delta < 1")
    return float(delta)


def certify(trainer: Trainer, state, n_tasks: int = 1000, delta: float | None = None,
            seed_ids=None, batch: int = 100, samples_per_task: int = 10,
            initial_cost=None, spans="auto", span_samples: int = SPAN_SAMPLES,
            span_episodes: int = SPAN_EPISODES, seed_groups="auto",
            seconds: dict | None = None) -> list[dict]:
    """One certificate dict per seed (keys `FIELDS`, and `SPAN_FIELDS` unless `spans` is None)
    for a PB-LRL `LoopState` [S].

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
      spans: span certificates (`span_certificates`): "auto", a list of span lengths, or None
        (none: only the one-window certificate).
      span_samples: L of the span certificates (fresh thetas per span task).
      span_episodes: E, zero-shot episodes of each of those thetas.
      seed_groups: the seeds' evaluations run in this many groups side by side from threads
        (`group_count`; "auto": one per core on a CPU): one jitted call keeps XLA's CPU runtime
        near one core.
      seconds: (optional) a dict that receives the wall seconds of each evaluation, compile
        included, added up over adaptive N's groups: "heldout", "posterior", "span".
    """
    seconds = {} if seconds is None else seconds
    delta = _check(trainer, n_tasks, delta, samples_per_task)
    check_groups(seed_groups, state.task_index.shape[0])  # before any rollout too
    if spans is not None:  # checked before any rollout, so a bad value costs nothing
        _check_span_args(trainer, state, spans, span_samples, span_episodes)
    n_seeds = state.task_index.shape[0]
    seed_ids = np.arange(n_seeds) if seed_ids is None else np.asarray(seed_ids)
    n_win = np.asarray(state.method.last_window.n)
    if float(np.min(n_win)) < 1:
        raise ValueError("no meta update has happened yet: nothing to certify")

    def part(sub_state, sub_ids, sub_init):
        return _certify_checked(trainer, sub_state, n_tasks, delta, sub_ids, batch,
                                samples_per_task, sub_init, spans, span_samples, span_episodes,
                                seed_groups, seconds)

    if len(set(n_win.tolist())) != 1:
        return _by_window_length(state, n_win, seed_ids, initial_cost, part)
    return part(state, seed_ids, initial_cost)


def _certify_checked(trainer: Trainer, state, n_tasks, delta, seed_ids, batch, samples_per_task,
                     initial_cost, spans, span_samples, span_episodes, seed_groups,
                     seconds) -> list[dict]:
    """`certify` of seeds whose last windows have one length, its arguments checked. The
    evaluations' programs (held-out, posterior, span) are compiled side by side before the
    first runs (`programs.compile_ahead`); each part's seconds count the compile it waits for."""
    groups = group_count(seed_groups, state.task_index.shape[0])
    n = int(np.asarray(state.method.last_window.n)[0])
    window = _window_jobs(trainer, state, n, n_tasks, seed_ids, min(batch, n_tasks),
                          samples_per_task, groups)
    span = None if spans is None else _span_job(trainer, state, spans, span_samples, seed_ids,
                                                None, span_episodes, seed_groups)
    jobs = dict(window["jobs"], **({} if span is None else {"span": span["job"]}))
    # One compile per program: the first call's arguments give the shapes.
    ahead = compile_ahead({k: (p, g, calls[0]) for k, (p, g, calls) in jobs.items()})
    outs = {}
    for name, (_, groups_, calls) in jobs.items():  # held-out, posterior, span, as before
        with _timed(seconds, name):
            exe = ahead[name].result()
            outs[name] = [jax.tree.map(np.asarray, by_groups(exe, groups_, *args))
                          for args in calls]
    out = _window_certificates(trainer, state, n, n_tasks, delta, seed_ids, samples_per_task,
                               initial_cost, window["starts"], outs["heldout"],
                               outs["posterior"][0])
    if span is not None:
        with _timed(seconds, "span"):
            rows = _span_rows(trainer, state, span, delta, *outs["span"][0], seed_ids,
                              heldout_cost=[x["posterior_heldout_cost"] for x in out],
                              initial_cost=initial_cost)
        for x, sp in zip(out, rows):
            x.update(sp)
    fam = trainer.family
    for x in out:
        # The headline is declared by the flags (budget.headline_of), never chosen by value.
        x["statement_of"] = budget.headline_of(spans)
        if x["statement_of"] == "span_bound":
            x["statement_confidence"] = x["span_confidence"]
            x["statement"] = statements.span_statement(x, fam, x["statement_confidence"])
        else:
            x["statement_confidence"] = x["posterior_confidence"]
            x["statement"] = statements.window_statement(x, fam, x["statement_confidence"])
    return out


@contextlib.contextmanager
def _timed(seconds: dict, part: str):
    """Adds the wall seconds of the block to `seconds[part]` (the outputs are numpy arrays by
    the block's end, so the device work is inside)."""
    t0 = time.perf_counter()
    yield
    seconds[part] = seconds.get(part, 0.0) + time.perf_counter() - t0


def _check_span_args(trainer: Trainer, state, spans, span_samples, span_episodes) -> None:
    """Refuses bad span settings before any rollout: samples and episodes >= 1, the declared
    lengths (`span_candidates`), and, with a fixed N, a declared length that no seed's known
    priors reach (`span_reach`: then a function of N and the ring's size, not of the data).
    "auto", and any declared list under adaptive N (where the window starts, and so the reach,
    depend on the training costs), keep such a length as an unavailable candidate instead, so
    the declared J stands."""
    for flag, v in (("--span-samples", span_samples), ("--span-episodes", span_episodes)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{flag}={v!r} must be an integer >= 1")
    t_end = int(np.asarray(state.task_index).max())
    cands = span_candidates(trainer.config, t_end, spans)
    if spans == "auto" or budget.adaptive_rule(trainer.config) is not None:
        return
    longest = span_reach(all_prior_entries(state.method, t_end), t_end)
    if max(cands) > longest:
        far = [n for n in cands if n > longest]
        h = state.method.history
        ring = "" if h is None else (
            f" (this run keeps the priors of its last {h.start.shape[-1]} window starts: "
            "`prior_history`, which a resume may raise for the windows to come)")
        raise ValueError(
            f"--span={','.join(map(str, cands))} is invalid: span {far[0]} needs the prior in "
            f"force at task {t_end - far[0]}, but the oldest prior this run keeps is from task "
            f"{t_end - longest}{ring}; allowed span lengths here: at most {longest}")


def _by_window_length(state, n_win, seed_ids, initial_cost, part) -> list[dict]:
    """Adaptive N: seeds whose last windows differ in length are certified in groups of equal
    length (`part(state, seed_ids, initial_cost)` of the group: one compiled program per
    length), then put back in seed order."""
    init = None if initial_cost is None else np.asarray(initial_cost)
    out = [None] * len(seed_ids)
    for length in sorted(set(n_win.tolist())):
        idx = np.nonzero(n_win == length)[0]
        sub = part(jax.tree.map(lambda x: x[idx], state), seed_ids[idx],
                   None if init is None else init[idx])
        for i, cert in zip(idx, sub):
            out[i] = cert
    return out


def _window_jobs(trainer: Trainer, state, n: int, n_tasks: int, seed_ids, batch: int, L: int,
                 groups: int) -> dict:
    """The one-window certificate's evaluations, each (program, seed groups, [the arguments of
    each call]): "heldout" (P_k's and P_{k+1}'s costs on the M held-out tasks: two calls of one
    program) and "posterior" (window k's tasks re-created, L fresh thetas of P_{k+1} each); and
    each seed's window start."""
    ms = state.method
    # Window k ends where the current (open) window began.
    starts = np.asarray(state.task_index) - np.asarray(ms.window.count).astype(np.int64) - n
    run_heldout, run_posterior = window_programs(trainer, n, n_tasks, batch, L)
    sid = jnp.asarray(seed_ids)
    return dict(starts=starts, jobs={
        "heldout": (run_heldout, groups, [(sid, ms.last_window.dist), (sid, ms.dist)]),
        "posterior": (run_posterior, groups,
                      [(sid, state.key, jnp.asarray(starts, jnp.int32), ms.dist)])})


def _window_certificates(trainer: Trainer, state, n: int, n_tasks: int, delta: float,
                         seed_ids, L: int, initial_cost, starts, heldout, posterior) -> list[dict]:
    """The one-window certificate (`FIELDS`) of every seed, whose last windows all have n tasks,
    from its evaluations (`_window_jobs`): `heldout` = (costs of P_k, of P_{k+1}) on the
    held-out tasks, `posterior` = (costs, clipped fractions, task parameters) of window k's
    tasks re-created for P_{k+1}."""
    ms = state.method
    lw = ms.last_window
    h_pk, h_post = heldout
    post_costs, post_clipped, task_params = posterior
    kl_k = np.asarray(_kl_rows(lw.dist, lw.prior))
    kl_post = np.asarray(_kl_rows(ms.dist, lw.prior))
    # Adaptive N: the certified window is chosen by the data; its statements (those that take
    # the window's tasks as the sample: test_bound_pk, Maurer's step of posterior_bound) pay a
    # union over every window it could be. 1 for a fixed N.
    choices = window_choices(trainer.config)
    _check_reached_lengths(trainer.config, state)
    init = None if initial_cost is None else np.asarray(initial_cost)
    # Per-seed values from host copies: indexing a device array is a dispatch (and, the first
    # time in a process, a compile) per element.
    trained, win_cost = np.asarray(state.task_index), np.asarray(lw.cost)
    return [_seed_certificate(
        trainer.family, n, n_tasks, delta, L, choices, seed=int(seed_ids[i]),
        tasks_trained=int(trained[i]), start=int(starts[i]),
        window_cost=float(win_cost[i]), kl_k=kl_k[i], kl_post=float(kl_post[i]),
        post_costs=post_costs[i], post_clipped=post_clipped[i], task_params=task_params[i],
        h_pk=h_pk[i], h_post=h_post[i], init=None if init is None else float(init[i]))
        for i in range(len(seed_ids))]


def _check_reached_lengths(config, state) -> None:
    """Adaptive N: every window length the run's state holds (the last closed window's and the
    open one's) must be one `window_lengths` counts, else the union is not the run's (a run
    whose rule was computed in arithmetic that `methods.pblrl.reachable_window_lengths` does
    not model): refused, naming the length."""
    if budget.adaptive_rule(config) is None:
        return
    ms = state.method
    held = set(np.asarray(ms.last_window.n).astype(int).tolist()) | set(
        np.asarray(ms.adaptive.n).astype(int).tolist())
    stray = sorted(held - set(window_lengths(config)))
    if stray:
        raise ValueError(f"adaptive N: this run holds a window of {stray[0]} tasks, which the "
                         f"rule's reachable lengths {window_lengths(config)} lack; the union "
                         "over window choices would not cover it")


def _klinv(q: float, rhs: float) -> float:
    return float(_kl_inverse(jnp.float32(q), jnp.float32(rhs)))


def _seed_certificate(family, n, n_tasks, d, L, choices, *, seed, tasks_trained, start,
                      window_cost, kl_k, kl_post, post_costs, post_clipped, task_params, h_pk,
                      h_post, init) -> dict:
    """One seed's `FIELDS` from its window's numbers (float32 kl-inverses, as the loop's;
    kl_k: f32, the training-time KL). `d`: the statement delta; `choices`: K, the windows the
    certified one could be (adaptive N; 1 for a fixed N)."""
    lo, hi = family.return_bounds
    wc, dw = window_cost, d / choices
    # The training-time window bound, with the loop's own arithmetic (bounds.py): at d, the
    # loop's objective (under adaptive N not a statement: budget.ADAPTIVE_DIAGNOSTICS).
    b_sqrt = float(_sqrt_bound(wc, kl_k, n, d))
    b_klinv = float(_kl_inverse_bound(wc, kl_k, n, d))
    # Both of its steps read the window's recorded costs, which chose the window under adaptive
    # N: delta / K in each (with K = 1 unchanged). It is >= test_bound_pk's inverse.
    b_mc = float(_kl_inverse_bound(_klinv(wc, math.log(2.0 / dw) / n), kl_k, n, dw))
    c_l = float(post_costs.mean())
    # Given the training run, the fresh thetas are independent whichever window it chose:
    # the sample step needs no union.
    s_bound = _klinv(c_l, math.log(1.0 / d) / (n * L))
    b_post = _klinv(s_bound, (kl_post + math.log(2.0 * math.sqrt(n) / dw)) / n)
    hp, hq = float(h_pk.mean()), float(h_post.mean())
    vacuous = bool(b_post >= VACUOUS or (init is not None and b_post >= init))
    guarantee = lo + (1.0 - b_post) * (hi - lo)
    return dict(
        seed=seed, tasks_trained=tasks_trained, window_tasks=n,
        window_start=start, window_cost=wc, kl=float(kl_k), bound_sqrt=b_sqrt,
        bound_klinv=b_klinv, bound_klinv_mc=b_mc,
        test_bound_pk=_klinv(wc, math.log(1.0 / dw) / n),
        heldout_tasks=n_tasks, heldout_cost=hp, heldout_cost_std=float(h_pk.std()),
        heldout_cost_se=_standard_error(h_pk),
        heldout_test_bound=_klinv(hp, math.log(1.0 / d) / n_tasks),
        heldout_below_bound_klinv=bool(hp < b_klinv),
        heldout_below_bound_klinv_mc=bool(hp < b_mc), delta=d,
        posterior_samples_per_task=L, posterior_window_cost=c_l,
        posterior_sample_bound=s_bound, posterior_kl=kl_post,
        posterior_bound=b_post, posterior_confidence=1.0 - 2.0 * d,
        posterior_return_guarantee=float(guarantee),
        posterior_heldout_cost=hq, posterior_heldout_cost_se=_standard_error(h_post),
        posterior_heldout_test_bound=_klinv(hq, math.log(1.0 / d) / n_tasks),
        posterior_heldout_return=float(lo + (1.0 - hq) * (hi - lo)),
        posterior_heldout_below=bool(hq < b_post),
        clipped_step_fraction=float(post_clipped.mean()),
        return_guarantee_clipped=statements.clipped_return(family), initial_cost=init,
        vacuous=vacuous, window_task_params=task_params.tolist(),
        window_choices=choices,
    )


def _standard_error(costs: np.ndarray) -> float:
    """The standard error of a mean of M held-out costs: sample std (ddof 1) / sqrt(M); nan
    for M = 1. An estimate's spread, not a bound: mean +- 1.96 se is its ~95% interval."""
    m = costs.shape[0]
    return float(np.std(costs, ddof=1) / math.sqrt(m)) if m > 1 else float("nan")


# Span certificates (docs/GUARANTEES.md, "Span certificates").


def span_base(config) -> int:
    """The window length that span candidates are multiples of: N, or adaptive_n's n_init."""
    a = budget.adaptive_rule(config)
    return int(config.N) if a is None else int(a.n_init)


def span_candidates(config, tasks_trained: int, spans="auto") -> tuple[int, ...]:
    """The span lengths n to certify, fixed by the config and the number of tasks trained
    only (never by the data): "auto" is N x SPAN_MULTIPLES up to `tasks_trained`; or a list of
    distinct integers in [1, tasks_trained]."""
    if spans == "auto":
        base = span_base(config)
        out = tuple(m * base for m in SPAN_MULTIPLES if m * base <= tasks_trained)
        if not out:
            raise ValueError(f"no span fits: {tasks_trained} tasks trained, shortest span N = "
                             f"{base}")
        return out
    try:
        vals = [int(v) for v in spans]
    except (TypeError, ValueError):
        raise ValueError(f"--span={spans!r} is invalid: allowed 'auto' or integers "
                         "n1,n2,...") from None
    bad = [v for v, raw in zip(vals, spans) if v != raw or not 1 <= v <= tasks_trained]
    if not vals or bad or len(set(vals)) != len(vals):
        raise ValueError(f"--span={','.join(map(str, spans))} is invalid: allowed 'auto' or "
                         f"distinct integers in [1, {tasks_trained}] (the tasks trained)")
    return tuple(sorted(vals))


def prior_entries(method_state, i: int, tasks_trained: int) -> list:
    """Seed i's known priors as (first task in force, mu f64[d], log_var f64[d]), oldest first:
    the ring of past priors (`PriorHistory`), the last closed window's prior and the current
    one (equal starts hold equal priors: one is kept). Each was in force from its start until
    the next entry's start (every meta update writes the ring), so "the prior in force at task
    j" is known for every j from the oldest start on. `tasks_trained`: the state's task index
    (the open window began `window.count` tasks before it)."""
    ms = jax.device_get(method_state)  # host arrays: no dispatch per row

    def row(x):
        return np.asarray(x[i], np.float64)

    by_start = {}
    open_start = tasks_trained - int(np.asarray(ms.window.count[i]))
    n_last = int(np.asarray(ms.last_window.n[i]))
    by_start[open_start] = (open_start, row(ms.prior.mu), row(ms.prior.log_var))
    if n_last >= 1:
        s = open_start - n_last
        by_start[s] = (s, row(ms.last_window.prior.mu), row(ms.last_window.prior.log_var))
    h = ms.history
    if h is not None:
        starts = np.asarray(h.start[i])
        mu, lv = row(h.prior.mu), row(h.prior.log_var)
        for r in np.nonzero(starts >= 0)[0]:
            by_start[int(starts[r])] = (int(starts[r]), mu[r], lv[r])
    return [by_start[k] for k in sorted(by_start)]


def all_prior_entries(method_state, tasks_trained: int) -> list[list]:
    """`prior_entries` of every seed of `method_state` [S]."""
    ms = jax.device_get(method_state)
    return [prior_entries(ms, i, tasks_trained)
            for i in range(int(np.asarray(ms.window.count).shape[0]))]


def span_reach(entries: list[list], tasks_trained: int) -> int:
    """The longest span some seed can certify, from every seed's `prior_entries`:
    `tasks_trained` minus the earliest of their oldest known starts (a longer span starts
    before every seed's known priors). A function of the run's window starts (for a fixed N,
    of N and the ring's size), never of a certificate's sample."""
    return tasks_trained - min(e[0][0] for e in entries)


def prior_in_force(entries, j: int):
    """(start, mu, log_var) of the prior in force at task j, or None where j is older than the
    oldest known start."""
    best = None
    for e in entries:
        if e[0] <= j:
            best = e
    return best


def kl64(mu, log_var, mu0, log_var0) -> float:
    """KL(N(mu, e^log_var) || N(mu0, e^log_var0)) of diagonal Gaussians, float64, a sum."""
    return float(0.5 * np.sum(log_var0 - log_var
                              + (np.exp(log_var) + (mu - mu0) ** 2) / np.exp(log_var0) - 1.0))


def span_bound(sample_cost: float, kl_div: float, n: int, samples: int, delta: float,
               candidates: int) -> tuple[float, float]:
    """(S, B) of one span candidate, float64: S = kl^-1(c_L, ln(J / delta) / (n L)) (Hoeffding,
    kl form, n L fresh-theta costs), B = kl^-1(S, (KL + ln(2 sqrt(n) J / delta)) / n) (Maurer,
    prior fixed before the span's first task), J = the number of candidates (the union)."""
    d = delta / candidates
    s = bounds.kl_inverse64(sample_cost, math.log(1.0 / d) / (n * samples))
    return s, bounds.kl_inverse64(s, (kl_div + math.log(2.0 * math.sqrt(n) / d)) / n)


def span_certificates(trainer: Trainer, state, delta: float, spans="auto",
                      samples: int = SPAN_SAMPLES, seed_ids=None, heldout_cost=None,
                      initial_cost=None, task_batch: int | None = None,
                      episodes: int = SPAN_EPISODES, seed_groups="auto") -> list[dict]:
    """Span certificates of each seed's current distribution Q = P_{k+1} (keys SPAN_FIELDS).

    For each candidate length n (`span_candidates`, fixed before looking), the span is the last
    n tasks trained, [T - n, T), and its prior the one in force at task T - n (`prior_entries`),
    a function of the tasks before T - n only. The span's tasks are re-created from their keys;
    L = `samples` fresh thetas of Q on each (`SPAN_STREAM`) run E = `episodes` zero-shot
    episodes each (the n L theta costs are the independent samples); each
    candidate's bound (`span_bound`) takes delta / J for each of its two steps, so all J hold
    together with probability >= 1 - 2 delta and the smallest is reported. A candidate whose
    prior is older than the ring reaches is reported unavailable (it still counts in J).

    Args:
      trainer, state: as `certify`; `state` [S] after at least one meta update.
      delta: per seed, before the union over candidates (the caller divides it for joint
        statements).
      heldout_cost: f32[S] (optional) Q's mean cost on held-out tasks (`certify`'s
        posterior_heldout_cost), compared with the bound.
      initial_cost: f32[S] (optional) the initial policy's cost, for `span_vacuous`.
      task_batch: span tasks evaluated together (vmapped; default the family's
        `span_batch`).
      seed_groups: "auto" (`span_seed_groups`: one seed per call on a CPU, where the family's
        `span_batch` asks for it) or an integer, as `certify`'s.
    """
    seed_ids = np.arange(state.task_index.shape[0]) if seed_ids is None else np.asarray(seed_ids)
    span = _span_job(trainer, state, spans, samples, seed_ids, task_batch, episodes, seed_groups)
    program, groups, (args,) = span["job"]
    costs, clipped = map(np.asarray, by_groups(compiled(program, groups, *args), groups, *args))
    return _span_rows(trainer, state, span, delta, costs, clipped, seed_ids,
                      heldout_cost=heldout_cost, initial_cost=initial_cost)


def _span_job(trainer: Trainer, state, spans, samples: int, seed_ids, task_batch, episodes: int,
              seed_groups) -> dict:
    """The span certificates' one evaluation, as a job ("job": (program, seed groups, [its one
    call's arguments])), with what `_span_rows` reads: the candidates, every seed's known priors,
    the longest span evaluated and the tasks trained."""
    ms = state.method
    n_seeds = state.task_index.shape[0]
    trained = np.asarray(state.task_index)
    if len(set(trained.tolist())) != 1:
        raise ValueError(f"seeds have trained different task counts {sorted(set(trained))}")
    t_end = int(trained[0])
    cands = span_candidates(trainer.config, t_end, spans)
    entries = all_prior_entries(ms, t_end)
    # Only the tasks some seed's span can use are evaluated: a task's costs do not depend on
    # how many tasks before it are evaluated (its thetas come from its own index).
    reach = span_reach(entries, t_end)
    n_big = max([n for n in cands if n <= reach] or [min(cands)])
    fam_batch, one_seed = trainer.family.span_batch
    task_batch = fam_batch if task_batch is None else task_batch
    program = span_program(trainer, n_big, samples, min(task_batch, n_big), episodes)
    args = (jnp.asarray(seed_ids), state.key, jnp.full((n_seeds,), t_end - n_big, jnp.int32),
            ms.dist)
    return dict(job=(program, span_seed_groups(seed_groups, n_seeds, one_seed), [args]),
                cands=cands, entries=entries, n_big=n_big, t_end=t_end, samples=samples,
                episodes=episodes)


def _span_rows(trainer: Trainer, state, span: dict, delta: float, costs, clipped, seed_ids,
               heldout_cost=None, initial_cost=None) -> list[dict]:
    """Every seed's `SPAN_FIELDS` from the span evaluation's costs and clipped fractions
    f32[S, n_big, L] (`_span_job`)."""
    ms = state.method
    n_seeds = state.task_index.shape[0]
    cands, entries, n_big, t_end = span["cands"], span["entries"], span["n_big"], span["t_end"]
    samples, episodes = span["samples"], span["episodes"]
    J = len(cands)
    lo, hi = trainer.family.return_bounds
    out = []
    dist = jax.device_get(ms.dist)
    for i in range(n_seeds):
        mu, lv = (np.asarray(x[i], np.float64) for x in (dist.mu, dist.log_var))
        rows = []
        for n in cands:
            p0 = prior_in_force(entries[i], t_end - n)
            if p0 is None:
                rows.append(dict(tasks=n, start=t_end - n, available=False, bound=None))
                continue
            c_l = float(costs[i, n_big - n:].mean())
            kl_div = kl64(mu, lv, p0[1], p0[2])
            s_b, b = span_bound(c_l, kl_div, n, samples, delta, J)
            rows.append(dict(tasks=n, start=t_end - n, prior_start=p0[0], available=True,
                             sample_cost=c_l, sample_bound=s_b, kl=kl_div, bound=b,
                             clipped_step_fraction=float(clipped[i, n_big - n:].mean())))
        ok = [r for r in rows if r["available"]]
        if not ok:  # fixed N: span N always reaches the last window's prior
            oldest = entries[i][0][0]
            raise ValueError(f"seed {int(seed_ids[i])}: no span length reaches a known prior "
                             f"(oldest known from task {oldest}; candidates {list(cands)}): "
                             f"give --span lengths of at most {t_end - oldest}, or --span off")
        best = min(ok, key=lambda r: r["bound"])
        init = None if initial_cost is None else float(np.asarray(initial_cost)[i])
        vac = bool(best["bound"] >= VACUOUS or (init is not None and best["bound"] >= init))
        hq = None if heldout_cost is None else float(np.asarray(heldout_cost)[i])
        out.append(dict(
            span_bound=best["bound"], span_tasks=best["tasks"], span_start=best["start"],
            span_prior_start=best["prior_start"], span_kl=best["kl"],
            span_sample_cost=best["sample_cost"], span_sample_bound=best["sample_bound"],
            span_confidence=1.0 - 2.0 * delta, span_delta=delta / J, span_samples_per_task=samples,
            span_episodes_per_sample=episodes,
            span_candidates=rows, span_return_guarantee=float(lo + (1.0 - best["bound"]) * (hi - lo)),
            span_heldout_below=None if hq is None else bool(hq < best["bound"]),
            span_vacuous=vac, span_tasks_trained=t_end,
            span_clipped_step_fraction=best["clipped_step_fraction"]))
    return out
