"""Experiment configuration: static structure apart from traced hyper-parameters.

`Config` is a frozen, hashable dataclass. `Config.static()` holds what shapes the compiled
program (env, horizon, episode counts, network, optimiser kinds); `Config.hyper()` returns the
numbers a user may sweep (alpha, beta, lambda, delta, N, gamma) as a `Hyper` pytree of traced
leaves, so a sweep can `vmap` over them without recompiling.

Defaults learn with normalised costs on CartPole (see docs/DESIGN_CHOICES.md); `PAPER` holds the
paper's exact values.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax.numpy as jnp
from flax import struct

METHODS = ("pblrl", "single_task", "maml")
OPTIMIZERS = ("sgd", "adam")
INITS = ("flax", "authors", "paper")
REDUCTIONS = ("mean", "sum")
BASELINES = ("normalize", "time", "none")


@struct.dataclass
class Hyper:
    """Traced hyper-parameters (all f32[] leaves, so they vmap).

    Attributes:
      alpha: fine-tuning (inner) learning rate.
      beta: meta learning rate.
      lam: prior EMA rate lambda in [0, 1].
      delta: confidence parameter of the bound, in (0, 1).
      n: N, the meta-update period in tasks (a float holding an integer >= 1).
      gamma: discount of the fine-tuning VPG.
      maml_lr: MAML's inner (adaptation) SGD learning rate.
    """

    alpha: Any
    beta: Any
    lam: Any
    delta: Any
    n: Any
    gamma: Any
    maml_lr: Any = 0.1


@dataclasses.dataclass(frozen=True)
class Config:
    """One experiment. Every field is documented in docs/CONFIG.md."""

    env: str = "cartpole-goal"
    env_kwargs: tuple = (("s", 0.1),)
    method: str = "pblrl"
    seed: int = 0
    horizon: int = 300
    cost_episodes: int = 10
    finetune_episodes: int = 10
    episodes_per_update: int = 2
    hidden: tuple = (32, 32)
    # Traced hyper-parameters.
    alpha: float = 0.003
    beta: float = 0.03
    lam: float = 0.5
    delta: float = 0.01
    N: int = 50
    gamma: float = 0.99
    # Static choices.
    meta_optimizer: str = "adam"
    inner_optimizer: str = "adam"
    grad_reduction: str = "mean"
    init: str = "flax"
    init_std: float = 0.1
    baseline: str = "normalize"
    maml_order: int = 2
    maml_lr: float = 0.1

    def __post_init__(self):
        if isinstance(self.env_kwargs, dict):
            object.__setattr__(self, "env_kwargs", tuple(sorted(self.env_kwargs.items())))
        if isinstance(self.hidden, list):
            object.__setattr__(self, "hidden", tuple(self.hidden))
        validate(self)

    @property
    def env_kwargs_dict(self) -> dict:
        return dict(self.env_kwargs)

    def hyper(self) -> Hyper:
        f = lambda v: jnp.asarray(v, jnp.float32)
        return Hyper(
            alpha=f(self.alpha), beta=f(self.beta), lam=f(self.lam), delta=f(self.delta),
            n=f(self.N), gamma=f(self.gamma), maml_lr=f(self.maml_lr),
        )

    def replace(self, **kw) -> "Config":
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["env_kwargs"] = dict(self.env_kwargs)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Config":
        known = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(known))
        if unknown:
            raise ValueError(f"unknown config key(s) {unknown}; allowed: {sorted(known)}")
        return cls(**d)

    @property
    def episodes_per_task(self) -> int:
        return self.cost_episodes + self.finetune_episodes


# The paper's stated values: SGD with alpha = beta = 1e-4, lambda = 0.5, standard-normal prior
# and default policy, Algorithm 1's sum of the window's gradients, one VPG step per episode.
PAPER = dict(
    alpha=1e-4, beta=1e-4, lam=0.5, delta=0.01, meta_optimizer="sgd", inner_optimizer="sgd",
    grad_reduction="sum", init="paper", episodes_per_update=1, baseline="normalize",
)


def _fail(key: str, value: Any, allowed: str) -> None:
    raise ValueError(f"config {key}={value!r} is invalid: allowed {allowed}")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def validate(c: Config) -> None:
    """Raises ValueError naming the key, the value and what is allowed."""
    from envs import registry

    if c.env not in registry.names():
        _fail("env", c.env, f"one of {registry.names()}")
    allowed_kw = registry.task_kwargs(c.env)
    for k, v in c.env_kwargs:
        if k not in allowed_kw:
            _fail(f"env_kwargs.{k}", v, f"keys {sorted(allowed_kw)} for env {c.env!r}")
        if not (_is_num(v) or isinstance(v, (str, bool))):
            _fail(f"env_kwargs.{k}", v, "a finite number, a string or a boolean")
    if c.method not in METHODS:
        _fail("method", c.method, f"one of {METHODS}")
    for key in ("horizon", "cost_episodes", "finetune_episodes", "episodes_per_update"):
        v = getattr(c, key)
        lo = 0 if key == "cost_episodes" else 1
        if not _is_int(v) or v < lo:
            _fail(key, v, f"an integer >= {lo}")
    if c.method == "pblrl" and c.cost_episodes < 1:
        _fail("cost_episodes", c.cost_episodes, "an integer >= 1 for method 'pblrl'")
    if c.finetune_episodes % c.episodes_per_update:
        _fail("finetune_episodes", c.finetune_episodes,
              f"a multiple of episodes_per_update={c.episodes_per_update}")
    if not _is_int(c.seed) or c.seed < 0:
        _fail("seed", c.seed, "an integer >= 0")
    if not c.hidden or not all(_is_int(h) and h >= 1 for h in c.hidden):
        _fail("hidden", c.hidden, "a non-empty list of positive integers")
    if not _is_int(c.N) or c.N < 1:
        _fail("N", c.N, "an integer >= 1")
    if c.method == "maml" and c.cost_episodes < 2:
        _fail("cost_episodes", c.cost_episodes,
              "an integer >= 2 for method 'maml' (adaptation + evaluation episodes)")
    if c.maml_order not in (1, 2):
        _fail("maml_order", c.maml_order, "1 or 2")
    if c.method == "single_task" and c.episodes_per_task % c.episodes_per_update:
        _fail("episodes_per_update", c.episodes_per_update,
              f"a divisor of cost_episodes + finetune_episodes = {c.episodes_per_task} "
              "for method 'single_task'")
    for key in ("alpha", "beta", "init_std", "maml_lr"):
        v = getattr(c, key)
        if not _is_num(v) or v <= 0:
            _fail(key, v, "a finite number > 0")
    if not _is_num(c.delta) or not 0 < c.delta < 1:
        _fail("delta", c.delta, "a number with 0 < delta < 1")
    if not _is_num(c.lam) or not 0 <= c.lam <= 1:
        _fail("lam", c.lam, "a number with 0 <= lam <= 1")
    if not _is_num(c.gamma) or not 0 < c.gamma <= 1:
        _fail("gamma", c.gamma, "a number with 0 < gamma <= 1")
    for key, allowed in (("meta_optimizer", OPTIMIZERS), ("inner_optimizer", OPTIMIZERS),
                         ("grad_reduction", REDUCTIONS), ("init", INITS),
                         ("baseline", BASELINES)):
        if getattr(c, key) not in allowed:
            _fail(key, getattr(c, key), f"one of {allowed}")
