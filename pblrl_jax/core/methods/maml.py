"""MAML (Finn et al. 2017) in the lifelong stream, with VPG inner and outer losses.

State: meta-parameters phi (a point). Per task, with E_c = cost_episodes split as
E_a = ceil(E_c / 2) adaptation and E_e = E_c - E_a evaluation episodes:
  1. E_a episodes of phi; one SGD step on the VPG surrogate with lr `maml_lr` gives
     phi' = phi + maml_lr * grad J(phi).
  2. E_e fresh episodes of phi'; the post-adaptation loss is -J(phi'(phi)) on them (trajectories
     fixed), and its gradient w.r.t. phi is accumulated: through the inner update (order 2, the
     default) or with the inner gradient stopped (order 1, as the authors' code did, which is the
     gradient at phi').
  3. finetune_episodes episodes fine-tune phi' by VPG, as in the other methods.
Every N tasks, one optimiser step (meta_optimizer, lr beta) on phi with the window's mean (or
summed) meta-gradient. The per-task budget is E_a + E_e + finetune_episodes, the same as
PB-LRL's cost_episodes + finetune_episodes.

The meta-gradient estimator (`maml_estimator`):
  - "fixed_adaptation" (the default, and what every earlier run used): the gradient of
    -J(phi'(phi)) with the adaptation episodes held fixed. It leaves out the dependence of the
    adaptation episodes' distribution on phi, the known bias of MAML on RL (Foerster et al.
    2018, DiCE; Rothfuss et al. 2019, ProMP): its mean is not the gradient of the expected
    post-adaptation return.
  - "dice": adds that term, the score of the adaptation batch times the post-adaptation value,
      -(G_e - b) * grad_phi sum_{adaptation steps} log pi_phi(a_t | s_t),
    with G_e the evaluation episodes' mean discounted return and b a baseline that does not
    depend on this task's episodes (an EMA of earlier tasks' G_e, `DICE_BASELINE_RATE`), which
    is what DiCE's magic-box objective differentiates to at this order. With the "normalize"
    advantage baseline, (G_e - b) is divided by the same spread that normalises the evaluation
    advantages, so both terms estimate the gradient of one objective on one scale. Order 2 only
    (order 1 drops phi' 's dependence on phi, and with it the point of the correction).
  - "lvc": ProMP's low-variance curvature estimator (Rothfuss et al. 2019): "fixed_adaptation"
    with the inner step taken on `vpg.lvc_surrogate`, whose gradient is the same (so phi' and
    every episode are too) and whose Hessian adds the per-step products
    grad log pi_t grad log pi_t^T w_t. To first order in maml_lr, "dice"'s score term is
    the full product of the adaptation batch's scores with its weighted scores; LVC keeps its
    same-step part and drops the rest (zero in mean across episodes, not within one). So it
    is biased (by O(maml_lr^2) in a one-step bandit; by the dropped within-episode cross-step
    terms too in a longer episode), keeps no baseline, and has lower variance than "dice" at
    small steps. Order 2 only.
`meta_gradient` is the estimator alone (tests/methods/test_maml.py checks all three against the
exact gradient of a bandit's expected post-adaptation return, enumerated).
"""

from __future__ import annotations

from typing import ClassVar, Optional

import jax
import jax.numpy as jnp
from flax import struct

from pblrl_jax.core.checks import fail, is_int, is_num
from pblrl_jax.core.costs import trajectory_costs
from pblrl_jax.core.methods.common import (MethodContext, finetune, init_distribution,
                                      meta_period_done, no_meta_metrics, select)
from pblrl_jax.core.methods.method import Method, MethodConfig, static
from pblrl_jax.core.rollout import Trajectory, rollout
from pblrl_jax.core.vpg import (advantages, lvc_surrogate, make_optimizer, reward_to_go,
                           reward_to_go_moments, surrogate)

ORDERS = (1, 2)
ESTIMATORS = ("fixed_adaptation", "dice", "lvc")
DICE_BASELINE_RATE = 0.1  # EMA rate of the DiCE term's baseline b over earlier tasks' G_e


@struct.dataclass
class MAMLConfig(MethodConfig):
    """MAML's own options; flat keys `maml_lr`, `maml_order`, `maml_estimator`."""

    FLAT_PREFIX: ClassVar[str] = "maml_"
    lr: float = 0.1  # traced: the inner (adaptation) SGD step size
    order: int = static(2)  # ORDERS: 2 through the inner update, 1 with it stopped
    estimator: str = static("fixed_adaptation")  # ESTIMATORS: the meta-gradient (module doc)

    def validate(self, run) -> "MAMLConfig":
        if self.order not in ORDERS:
            fail("maml_order", self.order, f"one of {list(ORDERS)}")
        if self.estimator not in ESTIMATORS:
            fail("maml_estimator", self.estimator, f"one of {list(ESTIMATORS)}")
        if not is_num(self.lr) or self.lr <= 0:
            fail("maml_lr", self.lr, "a finite number > 0")
        if run.cost_episodes < 2:
            fail("cost_episodes", run.cost_episodes,
                 "an integer >= 2 for method 'maml' (adaptation + evaluation episodes)")
        if self.estimator in ("dice", "lvc") and self.order != 2:
            fail("maml_estimator", self.estimator,
                 f"'fixed_adaptation' with maml_order={self.order} ('{self.estimator}' needs "
                 "order 2)")
        if self.estimator == "dice" and is_int(run.parallel_tasks) and run.parallel_tasks > 1:
            fail("parallel_tasks", run.parallel_tasks, "1 with maml_estimator 'dice' (its "
                 "baseline is updated by every task, so a block's tasks are not independent)")
        return self


@struct.dataclass
class MAMLState:
    phi: jax.Array  # f32[d]
    opt_state: object
    grad_sum: jax.Array  # f32[d]
    count: jax.Array  # f32[]
    # "dice" only (None otherwise, so earlier runs' state and checkpoints are unchanged):
    # f32[2] = (EMA of earlier tasks' evaluation return G_e, tasks seen).
    value_baseline: Optional[jax.Array] = None


def split_episodes(cost_episodes: int) -> tuple[int, int]:
    """(adaptation, evaluation) episodes of MAML's meta phase."""
    n_adapt = -(-cost_episodes // 2)
    return n_adapt, cost_episodes - n_adapt


def init(ctx: MethodContext, cfg, key: jax.Array) -> MAMLState:
    phi = init_distribution(ctx, cfg, key).mu
    opt = make_optimizer(cfg.meta_optimizer)
    vb = jnp.zeros((2,), jnp.float32) if cfg.options.estimator == "dice" else None
    return MAMLState(phi=phi, opt_state=opt.init(phi), grad_sum=jnp.zeros_like(phi),
                     count=jnp.float32(0.0), value_baseline=vb)


def adapt(phi, traj: Trajectory, weights, lr, policy, order: int, objective=surrogate):
    """phi' = phi + lr * grad J(phi) (one inner VPG ascent step); order 1 stops its gradient.
    `objective`: the inner surrogate (`vpg.lvc_surrogate` for "lvc": the same phi', another
    derivative of it)."""
    g = jax.grad(objective)(phi, traj, weights, policy)
    if order == 1:
        g = jax.lax.stop_gradient(g)
    return phi + lr * g


def post_adaptation_loss(phi, traj_a, w_a, traj_e, w_e, lr, policy, order: int,
                         objective=surrogate):
    """-J(phi'(phi)) on the fixed evaluation trajectories: MAML's outer loss."""
    return -surrogate(adapt(phi, traj_a, w_a, lr, policy, order, objective), traj_e, w_e,
                      policy)


def evaluation_value(traj_e: Trajectory, gamma) -> jax.Array:
    """G_e: f32[], the evaluation episodes' mean discounted return (reward-to-go at t = 0;
    rewards are 0 past an episode's end)."""
    return jnp.mean(reward_to_go(traj_e.rewards, gamma)[0])


def meta_gradient(phi, traj_a, w_a, traj_e, w_e, lr, policy, order: int, estimator: str,
                  value=None, baseline=0.0, scale=1.0):
    """One task's meta-gradient of MAML's outer loss -J(phi'(phi)).

    Args:
      phi: f32[d] meta-parameters; traj_a / traj_e: adaptation / evaluation episodes (traj_e of
        phi'); w_a / w_e: their per-step weights f32[H, E] (advantages).
      estimator: "fixed_adaptation", "dice" or "lvc" (see the module doc).
      value, baseline, scale: "dice" only: G_e (f32[]), its baseline b, and the divisor of
        (G_e - b) (the evaluation advantages' normalising spread, or 1).
    Returns:
      f32[d].
    """
    objective = lvc_surrogate if estimator == "lvc" else surrogate
    g = jax.grad(post_adaptation_loss)(phi, traj_a, w_a, traj_e, w_e, lr, policy, order,
                                       objective)
    if estimator == "dice":
        n_a = traj_a.mask.shape[1]
        ones = traj_a.mask.astype(jnp.float32) * n_a  # surrogate divides by the episodes
        score = jax.grad(surrogate)(phi, traj_a, ones, policy)  # grad sum log pi_phi(tau_a)
        g = g - jax.lax.stop_gradient((value - baseline) / scale) * score
    return g


@struct.dataclass
class TaskWork:
    """One task's meta-gradient and episodes, computed from phi (fixed within a window)."""

    grad: jax.Array  # f32[d]
    value: Optional[jax.Array]  # f32[] G_e ("dice"), or None
    cost: jax.Array  # f32[]
    cost_returns: jax.Array  # f32[cost_episodes]
    finetune_returns: jax.Array  # f32[finetune_episodes]
    steps: jax.Array  # i32[]


def task_work(ctx: MethodContext, state: MAMLState, key, env_params, task_index, cfg) -> TaskWork:
    """Adaptation and evaluation episodes, the meta-gradient, the fine-tuning. Reads phi and,
    for "dice", the value baseline (updated every task: `parallel_tasks` refuses "dice")."""
    c, opts, fam, policy = cfg, cfg.options, ctx.family, ctx.policy
    n_a, n_e = split_episodes(c.cost_episodes)
    k_a, k_e, k_ft = jax.random.split(key, 3)
    phi = state.phi

    traj_a = rollout(k_a, phi, fam.env, env_params, policy, n_a, c.horizon)
    w_a = advantages(traj_a, c.gamma, c.baseline)
    phi_adapted = adapt(phi, traj_a, w_a, opts.lr, policy, opts.order)
    traj_e = rollout(k_e, phi_adapted, fam.env, env_params, policy, n_e, c.horizon)
    w_e = advantages(traj_e, c.gamma, c.baseline)
    value = None
    if opts.estimator == "dice":
        value = evaluation_value(traj_e, c.gamma)
        b_mean, b_n = state.value_baseline[0], state.value_baseline[1]
        baseline = jnp.where(b_n > 0, b_mean, 0.0)  # b from earlier tasks only
        spread = 1.0
        if c.baseline == "normalize":  # the divisor of the evaluation advantages
            rtg = reward_to_go(traj_e.rewards, c.gamma)
            spread = reward_to_go_moments(rtg, traj_e.mask.astype(jnp.float32))[1] + 1e-8
        g = meta_gradient(phi, traj_a, w_a, traj_e, w_e, opts.lr, policy, opts.order,
                          "dice", value, baseline, spread)
    else:
        g = meta_gradient(phi, traj_a, w_a, traj_e, w_e, opts.lr, policy, opts.order,
                          opts.estimator)

    _, ft_returns, ft_steps = finetune(ctx, c, k_ft, phi_adapted, env_params,
                                       c.finetune_episodes)
    return TaskWork(
        grad=g, value=value, cost=jnp.mean(trajectory_costs(traj_a, fam)),
        cost_returns=jnp.concatenate([traj_a.returns, traj_e.returns]),
        finetune_returns=ft_returns,
        steps=jnp.sum(traj_a.lengths) + jnp.sum(traj_e.lengths) + ft_steps)


def task_fold(ctx: MethodContext, state: MAMLState, work: TaskWork, task_index, cfg):
    """Accumulates the meta-gradient; the meta step every N tasks."""
    c, phi = cfg, state.phi
    grad_sum = state.grad_sum + work.grad
    count = state.count + 1.0
    is_meta = meta_period_done(task_index, c.N)
    scale = 1.0 / count if c.grad_reduction == "mean" else 1.0
    opt = make_optimizer(c.meta_optimizer)
    direction, opt_state = opt.update(grad_sum * scale, state.opt_state, phi)
    updated = MAMLState(phi=phi - c.beta * direction, opt_state=opt_state,
                        grad_sum=jnp.zeros_like(phi), count=jnp.float32(0.0),
                        value_baseline=state.value_baseline)
    kept = state.replace(grad_sum=grad_sum, count=count)
    new_state = select(is_meta, updated, kept)
    if work.value is not None:
        b_mean, b_n = state.value_baseline[0], state.value_baseline[1]
        rate = jnp.maximum(DICE_BASELINE_RATE, 1.0 / (b_n + 1.0))  # the mean until 1/rate tasks
        new_state = new_state.replace(
            value_baseline=jnp.stack([b_mean + rate * (work.value - b_mean), b_n + 1.0]))

    metrics = dict(
        cost_returns=work.cost_returns,
        finetune_returns=work.finetune_returns,
        cost=work.cost,
        steps=work.steps,
        **no_meta_metrics(),
    )
    metrics["is_meta"] = is_meta
    return new_state, metrics


def task_step(ctx: MethodContext, state: MAMLState, key, env_params, task_index, cfg):
    work = task_work(ctx, state, key, env_params, task_index, cfg)
    return task_fold(ctx, state, work, task_index, cfg)


METHOD = Method(name="maml", init=init, task_step=task_step, options=MAMLConfig,
                task_work=task_work, task_fold=task_fold, uses_window=True)
