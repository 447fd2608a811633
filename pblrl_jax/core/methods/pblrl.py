"""PB-LRL (Algorithm 1 of the paper) as an (init, task_step) pair over one state pytree.

Per task: theta ~ P; `cost_episodes` episodes of theta give the normalised cost c and its
gradient w.r.t. (mu, log_var) by the reparameterisation; a copy of theta is fine-tuned by VPG
for `finetune_episodes` episodes and thrown away. Every N tasks: one optimiser step on the
PAC-Bayes bound B(P) = mean window cost + sqrt((KL(P||P0) + ln(2 sqrt(N)/delta)) / (2N)), using
the recorded cost gradients (mean or sum over the window) plus the exact gradient of the
regulariser; then the prior EMA P0 <- (1 - lambda) P0 + lambda P. The bound reported for the
window uses the P that generated its costs and the prior fixed before its tasks were seen.

Two options from the paper's Section 6 (docs/EXTENSIONS.md), off by default (then the state and
the arithmetic are exactly the above):
- `adaptive_n`: the window length n is state, chosen at each meta update (so before the next
  window's first task) from the last two windows' mean costs and their standard errors; the
  window's bound uses its own n.
- `meta_steps: K > 1`: after the exact step, K - 1 more steps on the importance-sampled bound.
  The window's thetas, cost gradients and costs are kept (`TaskBuffer`); at a candidate P' the
  window cost is estimated with self-normalised weights w_i ~ p'(theta_i) / p_k(theta_i) and its
  gradient by the reparameterisation under the change of measure,
    d/d mu' = sum_i w_i g_i,   d/d log_var' = sum_i w_i g_i (theta_i - mu') / 2,
  (g_i = d cost_i / d theta at theta_i), which at P' = P_k is the recorded gradient. The KL term
  stays exact. Guard: a step is taken only where the weights' effective sample size
  (1 / sum w_i^2) is at least `meta_ess_min` * n both where it starts and where it ends.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from pblrl_jax.core import bounds
from pblrl_jax.core.checks import fail, is_int, is_num
from pblrl_jax.core.costs import cost_weights, trajectory_costs
from pblrl_jax.core.distributions import DiagGaussian, ema, kl, reparameterize
from pblrl_jax.core.methods.common import (MethodContext, finetune, init_distribution,
                                      meta_period_done, select)
from pblrl_jax.core.methods.method import Method, MethodConfig, static
from pblrl_jax.core.rollout import rollout
from pblrl_jax.core.vpg import make_optimizer, surrogate_grad


@dataclasses.dataclass(frozen=True)
class AdaptiveNConfig:
    """`adaptive_n`'s settings (static). The first window's size is n_init (default n_min);
    after each window n grows by `grow` where the window cost rose by more than z standard
    errors over the previous window's (unstable), shrinks by `grow` where it changed by less
    (stable but slow), and stays where it fell by more (learning); always within
    [n_min, n_max] (`_next_window_length`)."""

    n_min: int = 10
    n_max: int = 100
    n_init: Optional[int] = None  # None: n_min (resolved by `PBLRLConfig.validate`)
    grow: float = 2.0
    z: float = 1.0

    @classmethod
    def parse(cls, value) -> Optional["AdaptiveNConfig"]:
        """A flat `adaptive_n` value: a mapping (even {}) turns it on, missing keys taking their
        defaults; true = all defaults; false / null / () = off (None)."""
        if value is True:
            return cls()
        if value is False or value is None or value == ():
            return None
        if isinstance(value, cls):
            return value
        if isinstance(value, tuple) and all(isinstance(p, tuple) and len(p) == 2 for p in value):
            value = dict(value)  # the sorted-pairs form earlier Configs held
        if not isinstance(value, dict):
            fail("adaptive_n", value, "a mapping {n_min, n_max, n_init, grow, z}, true (the "
                 "defaults) or false (off)")
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(value) - set(names), key=str)
        if unknown:
            fail(f"adaptive_n.{unknown[0]}", value[unknown[0]], f"keys {sorted(names)}")
        return cls(**value)

    def to_flat(self) -> dict:
        """The mapping, keys sorted (the form stored runs hold)."""
        return dict(sorted(dataclasses.asdict(self).items()))

    def resolved(self) -> "AdaptiveNConfig":
        """Checked (ValueError naming the key) with n_init filled in and grow, z as floats."""
        for key in ("n_min", "n_max"):
            if not is_int(getattr(self, key)) or getattr(self, key) < 1:
                fail(f"adaptive_n.{key}", getattr(self, key), "an integer >= 1")
        if self.n_max < self.n_min:
            fail("adaptive_n.n_max", self.n_max, f"an integer >= n_min={self.n_min}")
        n_init = self.n_min if self.n_init is None else self.n_init
        if not is_int(n_init) or not self.n_min <= n_init <= self.n_max:
            fail("adaptive_n.n_init", n_init,
                 f"an integer in [n_min, n_max] = [{self.n_min}, {self.n_max}]")
        if not is_num(self.grow) or self.grow <= 1:
            fail("adaptive_n.grow", self.grow, "a number > 1")
        if not is_num(self.z) or self.z < 0:
            fail("adaptive_n.z", self.z, "a number >= 0")
        return dataclasses.replace(self, n_init=n_init, grow=float(self.grow), z=float(self.z))


# Priors kept for span certificates by default (`prior_history`): those in force at the last 21
# window starts, enough for spans of up to 20 windows (the default span candidates,
# certify.span_candidates, reach 20 N) with the initial prior still there after 20 meta updates.
PRIOR_HISTORY = 21


@struct.dataclass
class PBLRLConfig(MethodConfig):
    """PB-LRL's own options, the paper's Section 6 (docs/EXTENSIONS.md), all static and off by
    default (then the state and the arithmetic are Algorithm 1's); flat keys as named."""

    adaptive_n: Optional[AdaptiveNConfig] = static(None)  # None: a fixed window of N tasks
    meta_steps: int = static(1)  # meta steps per window; > 1: importance-sampled extra steps
    meta_ess_min: float = static(0.5)  # guard: least ESS / n of the weights for an extra step
    meta_buffer: int = static(0)  # tasks stored for meta_steps > 1 (0: N, or adaptive n_max)
    # Window-start priors kept for span certificates (PriorHistory): R keeps spans of up to
    # R - 1 windows certifiable. What a run keeps, not what it computes: out of the identity,
    # so a resume may change it (checkpoint restores the ring resized).
    prior_history: int = static(PRIOR_HISTORY)

    KEPT_OUT_OF_IDENTITY: ClassVar[tuple] = ("prior_history",)

    @property
    def adaptive(self) -> bool:
        """Whether the window length is state (`adaptive_n`) rather than N."""
        return self.adaptive_n is not None

    @property
    def buffered(self) -> bool:
        """Whether the window's tasks are kept for importance-sampled steps (meta_steps > 1)."""
        return self.meta_steps > 1

    @classmethod
    def from_flat(cls, flat: dict) -> "PBLRLConfig":
        flat = dict(flat)
        if "adaptive_n" in flat:
            flat["adaptive_n"] = AdaptiveNConfig.parse(flat["adaptive_n"])
        return super().from_flat(flat)

    def to_flat(self) -> dict:
        d = super().to_flat()
        d["adaptive_n"] = () if self.adaptive_n is None else self.adaptive_n.to_flat()
        return d

    def validate(self, run) -> "PBLRLConfig":
        """Checks; fills in adaptive_n's n_init and resolves meta_buffer (0 -> the largest
        window) where meta_steps > 1."""
        if run.cost_episodes < 1:
            fail("cost_episodes", run.cost_episodes, "an integer >= 1 for method 'pblrl'")
        a = None if self.adaptive_n is None else self.adaptive_n.resolved()
        if not is_int(self.meta_steps) or self.meta_steps < 1:
            fail("meta_steps", self.meta_steps, "an integer >= 1")
        if not is_num(self.meta_ess_min) or not 0 < self.meta_ess_min <= 1:
            fail("meta_ess_min", self.meta_ess_min, "a number with 0 < meta_ess_min <= 1")
        if not is_int(self.prior_history) or self.prior_history < 2:
            fail("prior_history", self.prior_history, "an integer >= 2 (window-start priors kept "
                 "for span certificates: spans of up to prior_history - 1 windows)")
        if not is_int(self.meta_buffer) or self.meta_buffer < 0:
            fail("meta_buffer", self.meta_buffer, "an integer >= 0 (0: the largest window)")
        buffer = self.meta_buffer
        if self.meta_steps > 1:
            need = run.N if a is None else a.n_max
            what = f"N={run.N}" if a is None else f"adaptive_n.n_max={a.n_max}"
            if buffer == 0:
                buffer = need
            elif buffer < need:
                fail("meta_buffer", buffer, f"an integer >= {what} (the window's tasks stored "
                     "for meta_steps > 1); for a sweep over N, set it to the largest N")
        return self.replace(adaptive_n=a, meta_buffer=buffer)

    def block_multiples(self, run) -> dict:
        if self.adaptive_n is None:
            return {"N": run.N}
        a = self.adaptive_n
        return {"adaptive_n.n_init": a.n_init, "adaptive_n.n_max": a.n_max,
                "adaptive_n.n_min": a.n_min}


@struct.dataclass
class Window:
    """Accumulators of the current window of N tasks."""

    grad: DiagGaussian  # sum of the tasks' cost gradients w.r.t. (mu, log_var)
    cost_sum: jax.Array  # f32[]
    count: jax.Array  # f32[]


@struct.dataclass
class LastWindow:
    """What the last closed window's bound was computed from (for held-out certificates).

    `dist` generated the window's costs and `prior` was fixed before its tasks; `n` is 0 until
    the first meta update.
    """

    dist: DiagGaussian
    prior: DiagGaussian
    cost: jax.Array  # f32[] mean cost of the window
    n: jax.Array  # f32[] tasks in the window


@struct.dataclass
class AdaptiveN:
    """The adaptive window length and what its rule reads (only with `adaptive_n`)."""

    n: jax.Array  # f32[] length of the current window, fixed before its first task
    cost_sq_sum: jax.Array  # f32[] sum of the current window's squared task costs
    prev_cost: jax.Array  # f32[] mean cost of the previous window
    prev_var: jax.Array  # f32[] variance of that mean (sample variance / n)
    have_prev: jax.Array  # bool[] whether a window has closed yet


@struct.dataclass
class TaskBuffer:
    """The current window's tasks, kept for importance-sampled meta steps (meta_steps > 1).

    Rows at and past the window's task count are stale and masked out."""

    theta: jax.Array  # f32[B, d] theta_i ~ P_k
    grad: jax.Array  # f32[B, d] d cost_i / d theta at theta_i
    cost: jax.Array  # f32[B]


@struct.dataclass
class PriorHistory:
    """A ring of the priors in force at the last R window starts (R = `prior_history`, the
    ring's length: the shape of `start`).

    The prior in force at task j is a function of the tasks before j only (it moves after a
    meta step, at a window's end), so any later tasks are an i.i.d. sample independent of it:
    what a span certificate needs (certify.span_certificates, docs/GUARANTEES.md).
    """

    prior: DiagGaussian  # leaves f32[R, d]; slot i took effect at task start[i]
    start: jax.Array  # i32[R] first task of the window it was in force for; -1: empty slot
    count: jax.Array  # i32[] entries written so far (the next goes to slot count mod R)


def history_init(prior: DiagGaussian, r: int = PRIOR_HISTORY) -> PriorHistory:
    """A ring of length `r` holding only `prior`, in force from task 0."""
    rows = jax.tree.map(lambda x: jnp.zeros((r,) + x.shape, x.dtype).at[0].set(x), prior)
    return PriorHistory(prior=rows, start=jnp.full((r,), -1, jnp.int32).at[0].set(0),
                        count=jnp.int32(1))


def empty_history_leaf(path: str, leaf: np.ndarray) -> np.ndarray:
    """A leaf of an empty ring (no entry: start -1, count 0), shaped like `leaf` (a leaf of
    `PriorHistory` at state path `path`): what a checkpoint written before the ring existed
    restores with (`checkpoint`)."""
    if path.endswith(".start"):
        return np.full(leaf.shape, -1, leaf.dtype)
    return np.zeros(leaf.shape, leaf.dtype)


def resize_history(leaves: dict, r: int) -> dict:
    """Stored ring leaves {path: array} (paths ending in .prior.mu, .prior.log_var, .start,
    .count; a leading seed axis [S, R_old, ...]) as a ring of length `r`, the same entries in the
    slots `history_push` would have put them in: the newest min(count, R_old, r) entries are
    kept, the rest of the slots are empty (start -1). `count` is unchanged, so the next push
    goes where it would in a run made with length r from the start, if it kept them."""
    count = next(np.asarray(v) for p, v in leaves.items() if p.endswith(".count"))
    r_old = next(np.asarray(v) for p, v in leaves.items() if p.endswith(".start")).shape[1]
    j = np.arange(r)
    c = count.astype(np.int64)[:, None]  # [S, 1]
    w = c - 1 - np.mod(c - 1 - j, r)  # newest write index landing in new slot j: [S, r]
    ok = (w >= 0) & (w >= c - r_old)
    src = np.where(ok, np.mod(w, r_old), 0)
    out = {}
    for p, v in leaves.items():
        v = np.asarray(v)
        if p.endswith(".count"):
            out[p] = v
            continue
        moved = np.take_along_axis(v, src.reshape(src.shape + (1,) * (v.ndim - 2)), axis=1)
        okb = ok.reshape(ok.shape + (1,) * (v.ndim - 2))
        out[p] = np.where(okb, moved, empty_history_leaf(p, moved))
    return out


def history_push(h: PriorHistory, prior: DiagGaussian, start: jax.Array,
                 pred: jax.Array) -> PriorHistory:
    """`h` with `prior` (in force from task `start`) written where `pred`; only the one row is
    rewritten (no select over the whole ring each task)."""
    slot = jnp.mod(h.count, h.start.shape[-1])

    def put(buf, new):
        old = jax.lax.dynamic_index_in_dim(buf, slot, 0, keepdims=False)
        return jax.lax.dynamic_update_index_in_dim(buf, jnp.where(pred, new, old), slot, 0)

    return PriorHistory(prior=jax.tree.map(put, h.prior, prior),
                        start=put(h.start, jnp.asarray(start, jnp.int32)),
                        count=h.count + pred.astype(jnp.int32))


@struct.dataclass
class PBLRLState:
    dist: DiagGaussian  # default policy P
    prior: DiagGaussian  # prior P0
    opt_state: object
    window: Window
    last_window: LastWindow
    # Present only where the option is on (`PBLRLConfig.adaptive` / `.buffered`), so a default
    # run's state (and checkpoint) is Algorithm 1's alone.
    adaptive: Optional[AdaptiveN] = None
    buffer: Optional[TaskBuffer] = None
    # Last, so that checkpoints written before it existed map leaf for leaf onto the others
    # (checkpoint.OPTIONAL_STATE: restored as a fresh ring). Always set by `init`.
    history: Optional[PriorHistory] = None


def _zeros_like_dist(d: DiagGaussian) -> DiagGaussian:
    return jax.tree.map(jnp.zeros_like, d)


def init(ctx: MethodContext, cfg, key: jax.Array) -> PBLRLState:
    dist = init_distribution(ctx, cfg, key)
    opt, opts = make_optimizer(cfg.meta_optimizer), cfg.options
    adaptive = buffer = None
    if opts.adaptive:
        zero = jnp.float32(0.0)
        adaptive = AdaptiveN(n=jnp.float32(opts.adaptive_n.n_init), cost_sq_sum=zero,
                             prev_cost=zero, prev_var=zero, have_prev=jnp.bool_(False))
    if opts.buffered:
        b, d = opts.meta_buffer, dist.mu.shape[0]
        buffer = TaskBuffer(theta=jnp.zeros((b, d), jnp.float32),
                            grad=jnp.zeros((b, d), jnp.float32), cost=jnp.zeros((b,), jnp.float32))
    return PBLRLState(
        dist=dist, prior=dist, opt_state=opt.init(dist),
        window=Window(grad=_zeros_like_dist(dist), cost_sum=jnp.float32(0.0), count=jnp.float32(0.0)),
        last_window=LastWindow(dist=dist, prior=dist, cost=jnp.float32(0.0), n=jnp.float32(0.0)),
        adaptive=adaptive, buffer=buffer, history=history_init(dist, opts.prior_history),
    )


@struct.dataclass
class TaskWork:
    """What one task contributes, computed from P alone (so a window's tasks can run in
    parallel, `parallel_tasks`)."""

    theta: jax.Array  # f32[d] theta ~ P
    g_theta: jax.Array  # f32[d] d cost / d theta
    grad: DiagGaussian  # d cost / d (mu, log_var)
    cost: jax.Array  # f32[]
    cost_returns: jax.Array  # f32[cost_episodes]
    finetune_returns: jax.Array  # f32[finetune_episodes]
    steps: jax.Array  # i32[]


def task_work(ctx: MethodContext, state: PBLRLState, key, env_params, task_index, cfg) -> TaskWork:
    """Sample theta ~ P, roll it out for the cost and its gradient, fine-tune a copy. Reads only
    `state.dist`, which is fixed within a window."""
    fam, policy = ctx.family, ctx.policy
    k_eps, k_cost, k_ft = jax.random.split(key, 3)

    eps = jax.random.normal(k_eps, state.dist.mu.shape)
    theta = reparameterize(state.dist, eps)
    traj = rollout(k_cost, theta, fam.env, env_params, policy, cfg.cost_episodes, cfg.horizon)
    cost = jnp.mean(trajectory_costs(traj, fam))
    w = cost_weights(traj, fam)
    g_theta = surrogate_grad(theta, traj, w, policy)
    # Chain rule through theta = mu + exp(log_var / 2) * eps.
    g = DiagGaussian(mu=g_theta, log_var=g_theta * eps * state.dist.std * 0.5)

    _, ft_returns, ft_steps = finetune(ctx, cfg, k_ft, theta, env_params, cfg.finetune_episodes)
    return TaskWork(theta=theta, g_theta=g_theta, grad=g, cost=cost, cost_returns=traj.returns,
                    finetune_returns=ft_returns, steps=jnp.sum(traj.lengths) + ft_steps)


def task_fold(ctx: MethodContext, state: PBLRLState, work: TaskWork, task_index, cfg):
    """Adds a task's work to the window; closes the window with the meta update where due."""
    cost = work.cost
    window = Window(
        grad=jax.tree.map(jnp.add, state.window.grad, work.grad),
        cost_sum=state.window.cost_sum + cost,
        count=state.window.count + 1.0,
    )
    if cfg.options.adaptive:
        state = state.replace(adaptive=state.adaptive.replace(
            cost_sq_sum=state.adaptive.cost_sq_sum + cost ** 2))
    if cfg.options.buffered:
        i = state.window.count.astype(jnp.int32)
        b = state.buffer
        state = state.replace(buffer=TaskBuffer(
            theta=b.theta.at[i].set(work.theta), grad=b.grad.at[i].set(work.g_theta),
            cost=b.cost.at[i].set(cost)))
    new_state, meta = _maybe_meta_update(state, window, task_index, cfg)
    metrics = dict(
        cost_returns=work.cost_returns,
        finetune_returns=work.finetune_returns,
        cost=cost,
        steps=work.steps,
        **meta,
    )
    return new_state, metrics


def task_step(ctx: MethodContext, state: PBLRLState, key, env_params, task_index, cfg):
    work = task_work(ctx, state, key, env_params, task_index, cfg)
    return task_fold(ctx, state, work, task_index, cfg)


def _maybe_meta_update(state: PBLRLState, window: Window, task_index, c):
    """The meta step, applied where task_index + 1 is a multiple of N, or where the window
    reaches its adaptive length (a select, not a branch: N is traced, and the step is cheap)."""
    opts = c.options
    if opts.adaptive:
        is_meta = window.count >= state.adaptive.n
        n_bound = state.adaptive.n
    else:
        is_meta = meta_period_done(task_index, c.N)
        n_bound = c.N
    n = window.count
    mean_cost = window.cost_sum / jnp.maximum(n, 1.0)
    scale = 1.0 / jnp.maximum(n, 1.0) if c.grad_reduction == "mean" else 1.0
    g_cost = jax.tree.map(lambda x: x * scale, window.grad)

    def regulariser(d):
        return bounds.sqrt_regularizer(kl(d, state.prior), n_bound, c.delta)

    g_reg = jax.grad(regulariser)(state.dist)
    grad = jax.tree.map(jnp.add, g_cost, g_reg)
    opt = make_optimizer(c.meta_optimizer)
    direction, opt_state = opt.update(grad, state.opt_state, state.dist)
    dist = jax.tree.map(lambda p, u: p - c.beta * u, state.dist, direction)
    extra = {}
    if opts.buffered:
        dist, opt_state, extra = _importance_steps(state, dist, opt_state, n, regulariser, c)
    prior = ema(state.prior, dist, c.lam)

    kl_div = kl(state.dist, state.prior)
    meta = dict(
        is_meta=is_meta,
        window_cost=mean_cost,
        kl=kl_div,
        bound_sqrt=bounds.sqrt_bound(mean_cost, kl_div, n_bound, c.delta),
        bound_klinv=bounds.kl_inverse_bound(mean_cost, kl_div, n_bound, c.delta),
        **extra,
    )
    adaptive = state.adaptive
    if opts.adaptive:
        meta["window_n"] = n
        adaptive = _next_window_length(adaptive, mean_cost, n, opts.adaptive_n, c.parallel_tasks)
    meta = {k: (v if k == "is_meta" else jnp.where(is_meta, v, jnp.nan)) for k, v in meta.items()}

    empty = Window(grad=_zeros_like_dist(state.dist), cost_sum=jnp.float32(0.0),
                   count=jnp.float32(0.0))
    last = LastWindow(dist=state.dist, prior=state.prior, cost=mean_cost, n=n)
    updated = PBLRLState(dist=dist, prior=prior, opt_state=opt_state, window=empty,
                         last_window=last, adaptive=adaptive, buffer=state.buffer)
    kept = state.replace(window=window, history=None)
    new_state = select(is_meta, updated, kept)
    # The new prior is in force from the next task on: the next window's start.
    history = history_push(state.history, prior, task_index + 1, is_meta)
    return new_state.replace(history=history), meta


def _next_window_length(a: AdaptiveN, mean_cost, n, rule: AdaptiveNConfig,
                        block: int = 1) -> AdaptiveN:
    """The adaptive rule, at the close of a window of n tasks with mean cost `mean_cost`.

    d = mean cost - previous window's mean cost, se = sqrt(var_mean + previous var_mean)
    (var_mean: the window's sample variance of task costs / n). d > z se: the cost rose beyond
    its noise (unstable): n <- ceil(grow n). |d| <= z se: no significant change (stable but
    slow): n <- floor(n / grow). d < -z se: learning: n stays. Clipped to [n_min, n_max]; the
    first window keeps n_init. Uses only closed windows, so the next window's length is fixed
    before its first task. With `parallel_tasks` B > 1 the grown and shrunk lengths are rounded
    (up and down) to multiples of B, so windows stay whole blocks.
    """
    var_tasks = jnp.maximum(a.cost_sq_sum / n - mean_cost ** 2, 0.0) * n / jnp.maximum(n - 1.0, 1.0)
    var_mean = var_tasks / n
    d = mean_cost - a.prev_cost
    tol = rule.z * jnp.sqrt(var_mean + a.prev_var)
    grown, shrunk = window_length_moves(a.n, rule, block)
    n_next = jnp.where(d > tol, grown, jnp.where(jnp.abs(d) <= tol, shrunk, a.n))
    n_next = jnp.where(a.have_prev, n_next, a.n)
    return AdaptiveN(n=n_next.astype(jnp.float32), cost_sq_sum=jnp.float32(0.0),
                     prev_cost=mean_cost, prev_var=var_mean, have_prev=jnp.bool_(True))


def window_length_moves(n, rule: AdaptiveNConfig, block: int = 1, xp=jnp):
    """(grown, shrunk): the two lengths `_next_window_length` can move a window of length n
    (f32, any shape) to, in float32: ceil(n grow / B) B capped at n_max, floor(n / grow / B) B
    floored at n_min (B = `parallel_tasks`). Division and multiplication by B = 1 are exact:
    the sequential rule unchanged bit for bit. `xp`: jax.numpy (the loop's), or numpy for the
    same formula in IEEE float32 on the host (`reachable_window_lengths`)."""
    if xp is np:  # the constants as the loop's jaxpr holds them: float32
        n, g, b = np.asarray(n, np.float32), np.float32(rule.grow), np.float32(block)
    else:
        g, b = rule.grow, block
    grown = xp.minimum(xp.ceil(n * g / b) * b, rule.n_max)
    shrunk = xp.maximum(xp.floor(n / g / b) * b, rule.n_min)
    return grown, shrunk


def reachable_window_lengths(rule: AdaptiveNConfig, block: int = 1) -> tuple[int, ...]:
    """Every window length the adaptive rule can reach from n_init, sorted: the closure of
    {n_init} under `window_length_moves` (or keeping n). The loop's compiled rule is one
    arithmetic: XLA on a CPU computes x / grow as x * (1 / grow), which differs from a float32
    division in the last bit for many x (grow 1.2: 18 shrinks to floor(15.0) = 15 compiled,
    floor(14.999999) = 14 divided).
    Whether a backend's compiler does so is its own choice, so each step takes the moves of
    both: the rule compiled here (jax.jit, the loop's constants) and the same formula in IEEE
    float32 (numpy). For grow 1.5 and 2.0 they agree; for grow 1.2 from 10 in [5, 200] the
    compiled rule alone reaches 79 lengths, IEEE alone 89 (7, 9, 11, ...), both 100. What
    certify's union over window choices counts (docs/GUARANTEES.md, "Adaptive N")."""
    lengths = np.arange(rule.n_min, rule.n_max + 1, dtype=np.float32)
    compiled = jax.jit(lambda n: window_length_moves(n, rule, block))(jnp.asarray(lengths))
    table = {}
    for grown, shrunk in (compiled, window_length_moves(lengths, rule, block, xp=np)):
        for n, g, s in zip(lengths, np.asarray(grown), np.asarray(shrunk)):
            table.setdefault(int(n), set()).update((int(g), int(s)))
    seen, todo = set(), [int(rule.n_init)]
    while todo:
        n = todo.pop()
        if n not in seen:
            seen.add(n)
            todo += [m for m in table[n] if m not in seen]
    return tuple(sorted(seen))


def importance_weights(dist: DiagGaussian, behaviour: DiagGaussian, theta: jax.Array,
                       n: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Self-normalised weights of the window's thetas for `dist` against `behaviour` (P_k).

    Args:
      dist, behaviour: diagonal Gaussians over f32[d].
      theta: f32[B, d] the buffer; rows >= n are masked out.
      n: f32[] tasks in the window (>= 1).
    Returns:
      (w: f32[B] summing to 1, zero on masked rows; ess: f32[] = 1 / sum w^2, in [1, n]).
    """
    def log_density(d):
        z = (theta - d.mu) ** 2 / d.var
        return -0.5 * jnp.sum(d.log_var + z, axis=-1)

    log_w = log_density(dist) - log_density(behaviour)
    valid = jnp.arange(theta.shape[0]) < n
    w = jax.nn.softmax(jnp.where(valid, log_w, -jnp.inf))
    return w, 1.0 / jnp.sum(w ** 2)


def importance_cost_grad(dist: DiagGaussian, buffer: TaskBuffer, w: jax.Array) -> DiagGaussian:
    """The window cost's gradient at `dist` under the change of measure (weights `w`)."""
    g_mu = w @ buffer.grad
    g_lv = w @ (buffer.grad * (buffer.theta - dist.mu)) * 0.5
    return DiagGaussian(mu=g_mu, log_var=g_lv)


def _importance_steps(state: PBLRLState, dist, opt_state, n, regulariser, c):
    """meta_steps - 1 steps on the importance-sampled bound from `dist` (after the exact step),
    each taken only where the ESS / n of the weights is >= meta_ess_min at both its ends."""
    opt = make_optimizer(c.meta_optimizer)
    buf, behaviour = state.buffer, state.dist
    scale = 1.0 if c.grad_reduction == "mean" else n  # "sum": n times the mean gradient
    threshold = c.options.meta_ess_min * n
    w_first, ess_first = importance_weights(dist, behaviour, buf.theta, n)

    def step(carry, _):
        # (w, ess) are the weights at d, carried so each step computes them once, at its end.
        d, o, taken, w, ess = carry
        g_cost = jax.tree.map(lambda x: x * scale, importance_cost_grad(d, buf, w))
        grad = jax.tree.map(jnp.add, g_cost, jax.grad(regulariser)(d))
        direction, o_new = opt.update(grad, o, d)
        d_new = jax.tree.map(lambda p, u: p - c.beta * u, d, direction)
        w_new, ess_new = importance_weights(d_new, behaviour, buf.theta, n)
        ok = (ess >= threshold) & (ess_new >= threshold)
        return (select(ok, d_new, d), select(ok, o_new, o), taken + ok,
                select(ok, w_new, w), select(ok, ess_new, ess)), None

    (dist, opt_state, taken, w, ess), _ = jax.lax.scan(
        step, (dist, opt_state, jnp.float32(0.0), w_first, ess_first), None,
        length=c.options.meta_steps - 1)
    extra = dict(meta_steps_taken=1.0 + taken, meta_ess_first=ess_first / n, meta_ess=ess / n,
                 meta_is_cost=w @ buf.cost)
    return dist, opt_state, extra


METHOD = Method(name="pblrl", init=init, task_step=task_step, options=PBLRLConfig,
                task_work=task_work, task_fold=task_fold, has_bound=True, uses_window=True)
