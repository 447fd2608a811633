"""Experiment configuration: one pytree, static structure apart from traced hyper-parameters.

`Config` is a `flax.struct` dataclass, in the manner of rejax. Fields marked
`struct.field(pytree_node=False)` are static: they shape the compiled program (env, horizon,
episode counts, network, optimiser kinds) and live in the pytree's structure. The other fields
(alpha, beta, lam, delta, N, gamma, maml_lr: `TRACED`) are its leaves: the jitted loop takes the
whole `Config` as an argument, so inside it those are tracers. A method can therefore read only
the static part as Python values, and a sweep is a `vmap` over a `Config` whose leaves are
stacked [G] arrays, one compiled program for the whole grid.

`validate` is the one validator. Each allowed-value list lives next to what implements it
(methods: `methods.REGISTRY`; optimisers: `vpg.OPTIMIZERS`; baselines: `vpg.BASELINES`; inits:
`methods.common.INITS`; MAML orders: `methods.maml.ORDERS`; envs and their arguments:
`envs.registry` and each family's factory) and is read from there.

Defaults learn with normalised costs on CartPole (see docs/DESIGN_CHOICES.md); `PAPER` holds the
paper's exact values.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

REDUCTIONS = ("mean", "sum")


# What a user's value can be (YAML and Python); jax rebuilds Configs with arrays, tracers and
# placeholders of its own.
_USER_TYPES = (int, float, str, bool, type(None), list, tuple, dict)


def _static(default):
    return struct.field(pytree_node=False, default=default)


@struct.dataclass
class Config:
    """One experiment. Every field is documented in docs/CONFIG.md."""

    env: str = _static("cartpole-goal")
    # Task arguments as sorted (key, value) pairs; missing ones take the family's defaults.
    env_kwargs: tuple = _static(())
    method: str = _static("pblrl")
    seed: int = _static(0)
    horizon: int = _static(300)
    cost_episodes: int = _static(10)
    finetune_episodes: int = _static(10)
    episodes_per_update: int = _static(2)
    hidden: tuple = _static((32, 32))
    # Traced hyper-parameters (pytree leaves).
    alpha: float = 0.003  # fine-tuning (inner) learning rate
    beta: float = 0.03  # meta learning rate
    lam: float = 0.5  # prior EMA rate lambda in [0, 1]
    delta: float = 0.01  # confidence of the bound, in (0, 1)
    N: int = 50  # meta-update period in tasks (traced as a float holding an integer)
    gamma: float = 0.99  # discount of the fine-tuning VPG
    # Static choices.
    meta_optimizer: str = _static("adam")
    inner_optimizer: str = _static("adam")
    grad_reduction: str = _static("mean")
    init: str = _static("flax")
    init_std: float = _static(0.1)
    baseline: str = _static("normalize")
    maml_order: int = _static(2)
    maml_lr: float = 0.1  # traced: MAML's inner (adaptation) SGD learning rate

    def __post_init__(self):
        # jax rebuilds a Config (with array or tracer leaves) on every unflatten: normalise and
        # validate only the user's construction, where the leaves are Python values.
        if not all(isinstance(getattr(self, k), _USER_TYPES) for k in TRACED):
            return
        if isinstance(self.env_kwargs, dict):
            object.__setattr__(self, "env_kwargs", tuple(sorted(self.env_kwargs.items())))
        if isinstance(self.hidden, list):
            object.__setattr__(self, "hidden", tuple(self.hidden))
        validate(self)

    @property
    def env_kwargs_dict(self) -> dict:
        return dict(self.env_kwargs)

    @property
    def episodes_per_task(self) -> int:
        return self.cost_episodes + self.finetune_episodes

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["env_kwargs"] = dict(self.env_kwargs)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Config":
        unknown = sorted(set(d) - set(FIELDS))
        if unknown:
            raise ValueError(f"unknown config key(s) {unknown}; allowed: {sorted(FIELDS)}")
        return cls(**d)

    def static_part(self) -> dict:
        """The static fields (what a compiled program depends on)."""
        return {k: getattr(self, k) for k in FIELDS if k not in TRACED}


FIELDS = tuple(f.name for f in dataclasses.fields(Config))
TRACED = tuple(f.name for f in dataclasses.fields(Config) if f.metadata.get("pytree_node", True))


def traced(config: Config) -> Config:
    """`config` with its traced leaves as f32 arrays: what the jitted loop is called with (a
    float32 N included, so every config gives the same arithmetic whatever Python type it was
    written with)."""
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), config)


def stack(configs: list[Config]) -> Config:
    """G configs that differ only in traced leaves -> one `Config` with f32[G] leaves."""
    static = {tuple(sorted(map(str, c.static_part().items()))) for c in configs}
    if len(static) != 1:
        raise ValueError("stacked configs must share every static field")
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x, jnp.float32) for x in xs]),
                        *configs)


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


def choices() -> dict:
    """{field: allowed values} for every field with a fixed set of values."""
    from envs import registry
    from pblrl_jax import methods, vpg
    from pblrl_jax.methods import common, maml

    return {"env": tuple(registry.names()), "method": tuple(methods.names()),
            "meta_optimizer": tuple(vpg.OPTIMIZERS), "inner_optimizer": tuple(vpg.OPTIMIZERS),
            "grad_reduction": REDUCTIONS, "init": tuple(common.INITS),
            "baseline": vpg.BASELINES, "maml_order": maml.ORDERS}


def validate(c: Config) -> None:
    """Checks every field; raises ValueError naming the key, the value and what is allowed.

    Completes `env_kwargs` with the family's defaults (so a validated config is resolved).
    """
    from envs import registry

    for key, allowed in choices().items():
        if getattr(c, key) not in allowed:
            _fail(key, getattr(c, key), f"one of {list(allowed)}")
    allowed_kw = registry.task_kwargs(c.env)
    for k, v in c.env_kwargs:
        if k not in allowed_kw:
            _fail(f"env_kwargs.{k}", v, f"keys {sorted(allowed_kw)} for env {c.env!r}")
    for key in ("horizon", "cost_episodes", "finetune_episodes", "episodes_per_update"):
        v = getattr(c, key)
        lo = 0 if key == "cost_episodes" else 1
        if not _is_int(v) or v < lo:
            _fail(key, v, f"an integer >= {lo}")
    try:  # the family's factory checks its own arguments' values
        family = registry.make(c.env, max_steps=c.horizon, **c.env_kwargs_dict)
    except ValueError as e:
        raise ValueError(f"config env_kwargs: {e}") from None
    object.__setattr__(c, "env_kwargs", tuple(sorted(family.kwargs.items())))
    if c.method == "pblrl" and c.cost_episodes < 1:
        _fail("cost_episodes", c.cost_episodes, "an integer >= 1 for method 'pblrl'")
    if c.finetune_episodes % c.episodes_per_update:
        _fail("finetune_episodes", c.finetune_episodes,
              f"a multiple of episodes_per_update={c.episodes_per_update}")
    if not _is_int(c.seed) or c.seed < 0:
        _fail("seed", c.seed, "an integer >= 0")
    if not c.hidden or not all(_is_int(h) and h >= 1 for h in c.hidden):
        _fail("hidden", list(c.hidden), "a non-empty list of positive integers")
    if not _is_int(c.N) or c.N < 1:
        _fail("N", c.N, "an integer >= 1")
    if c.method == "maml" and c.cost_episodes < 2:
        _fail("cost_episodes", c.cost_episodes,
              "an integer >= 2 for method 'maml' (adaptation + evaluation episodes)")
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
