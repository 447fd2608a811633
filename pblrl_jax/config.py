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
    # PB-LRL options (the paper's Section 6), off by default; see docs/EXTENSIONS.md.
    # Adaptive meta-update period as sorted (key, value) pairs (ADAPTIVE_N_DEFAULTS); () = off.
    adaptive_n: tuple = _static(())
    meta_steps: int = _static(1)  # meta steps per window; > 1: importance-sampled extra steps
    meta_ess_min: float = _static(0.5)  # guard: least ESS / n of the weights for an extra step
    meta_buffer: int = _static(0)  # tasks stored for meta_steps > 1 (0: N, or adaptive n_max)
    maml_estimator: str = _static("fixed_adaptation")  # MAML's meta-gradient (methods/maml.py)
    # How the policy is computed (policy.KERNELS): "fast" (logistic tanh, inverse-CDF sampling)
    # or "reference" (jnp.tanh, Gumbel-max; every run before the option). Same policy, another
    # random stream.
    kernels: str = _static("fast")
    # Tasks per parallel block (1: one task at a time). B > 1 runs each block's tasks vmapped
    # from the state at its start (P is fixed within a window); N must be a multiple of B.
    parallel_tasks: int = _static(1)

    def __post_init__(self):
        # jax rebuilds a Config (with array or tracer leaves) on every unflatten: normalise and
        # validate only the user's construction, where the leaves are Python values.
        if not all(isinstance(getattr(self, k), _USER_TYPES) for k in TRACED):
            return
        if isinstance(self.env_kwargs, dict):
            from envs.family import freeze  # nested task arguments made hashable

            object.__setattr__(self, "env_kwargs", tuple(sorted(
                (k, freeze(v)) for k, v in self.env_kwargs.items())))
        # adaptive_n: a mapping (even {}) turns it on, missing keys taking their defaults;
        # true = all defaults; false / null = off.
        a = self.adaptive_n
        if a is True or isinstance(a, dict):
            a = {**ADAPTIVE_N_DEFAULTS, **(a if isinstance(a, dict) else {})}
            object.__setattr__(self, "adaptive_n", tuple(sorted(a.items(), key=str)))
        elif a is False or a is None:
            object.__setattr__(self, "adaptive_n", ())
        if isinstance(self.hidden, list):
            object.__setattr__(self, "hidden", tuple(self.hidden))
        validate(self)

    @property
    def env_kwargs_dict(self) -> dict:
        """The task arguments as plain values (nested mappings as dicts)."""
        from envs.family import thaw

        return {k: thaw(v) for k, v in self.env_kwargs}

    @property
    def episodes_per_task(self) -> int:
        return self.cost_episodes + self.finetune_episodes

    @property
    def adaptive_n_dict(self) -> dict:
        return dict(self.adaptive_n)

    def to_dict(self) -> dict:
        """Every field, except the options added after the first release (`OPTIONAL`) where
        they hold the value that matches a run made before them (their default, or `LEGACY`'s
        value): such a run keeps its identity (and resumes)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
             if not (f.name in OPTIONAL and getattr(self, f.name) == OPTIONAL[f.name])
             and not (f.name in LEGACY and getattr(self, f.name) == LEGACY[f.name])}
        from envs.family import thaw

        d["env_kwargs"] = {k: thaw(v) for k, v in self.env_kwargs}
        if "adaptive_n" in d:
            d["adaptive_n"] = dict(self.adaptive_n)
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
# Fields added after the first release, with their defaults (left out of `to_dict` at default).
OPTIONAL = {"adaptive_n": (), "meta_steps": 1, "meta_ess_min": 0.5, "meta_buffer": 0,
            "maml_estimator": "fixed_adaptation", "parallel_tasks": 1}
# Fields whose default changed after runs were made: the value a stored config (a run
# directory's config.yaml, `yaml_config.stored_mapping`) means when it lacks the key. Left out of
# `to_dict` at that value, so those runs keep their identity.
LEGACY = {"kernels": "reference"}
# adaptive_n's keys: the first window's size is n_init (default n_min); after each window n
# grows by `grow` where the window cost rose by more than z standard errors over the previous
# window's (unstable), shrinks by `grow` where it changed by less (stable but slow), and stays
# where it fell by more (learning); always within [n_min, n_max]. See methods/pblrl.py.
ADAPTIVE_N_DEFAULTS = {"n_min": 10, "n_max": 100, "n_init": None, "grow": 2.0, "z": 1.0}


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
    from pblrl_jax import methods, policy, vpg
    from pblrl_jax.methods import common, maml

    return {"env": tuple(registry.names()), "method": tuple(methods.names()),
            "meta_optimizer": tuple(vpg.OPTIMIZERS), "inner_optimizer": tuple(vpg.OPTIMIZERS),
            "grad_reduction": REDUCTIONS, "init": tuple(common.INITS),
            "baseline": vpg.BASELINES, "maml_order": maml.ORDERS,
            "maml_estimator": maml.ESTIMATORS, "kernels": policy.KERNELS}


def validate(c: Config) -> None:
    """Checks every field; raises ValueError naming the key, the value and what is allowed.

    Completes `env_kwargs` with the family's defaults (so a validated config is resolved).
    """
    from envs import registry

    for key, allowed in choices().items():
        if key == "env" and registry.is_known(c.env):
            continue  # a registered family, or gymnax/<id> (checked by its factory)
        if getattr(c, key) not in allowed:
            more = ", or gymnax/<id> for a gymnax environment" if key == "env" else ""
            _fail(key, getattr(c, key), f"one of {list(allowed)}{more}")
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
    from envs.family import freeze

    object.__setattr__(c, "env_kwargs", tuple(sorted(
        (k, freeze(v)) for k, v in family.kwargs.items())))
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
    if c.maml_estimator in ("dice", "lvc") and c.maml_order != 2:
        _fail("maml_estimator", c.maml_estimator,
              f"'fixed_adaptation' with maml_order={c.maml_order} ('{c.maml_estimator}' "
              "needs order 2)")
    _validate_meta_options(c)
    _validate_parallel_tasks(c)


def _validate_parallel_tasks(c: Config) -> None:
    """parallel_tasks B: an integer >= 1; for B > 1 the method has the (task_work, task_fold)
    split, every window is a whole number of blocks (N, and adaptive_n's n_min, n_max, n_init,
    multiples of B), and nothing inside a block depends on an earlier task of the block."""
    from pblrl_jax import methods

    b = c.parallel_tasks
    if not _is_int(b) or b < 1:
        _fail("parallel_tasks", b, "an integer >= 1 (tasks per parallel block)")
    if b == 1:
        return
    if not methods.supports_parallel_tasks(c.method):
        _fail("parallel_tasks", b, f"1 for method {c.method!r} (it has no task_work/task_fold "
              "split, docs/EXTENDING.md)")
    if c.maml_estimator == "dice" and c.method == "maml":
        _fail("parallel_tasks", b, "1 with maml_estimator 'dice' (its baseline is updated by "
              "every task, so a block's tasks are not independent)")
    if c.method != "single_task" and c.adaptive_n == () and c.N % b:
        _fail("parallel_tasks", b, f"a divisor of N={c.N} (a window is a whole number of "
              "blocks)")
    for key, v in c.adaptive_n:
        if key in ("n_min", "n_max", "n_init") and v % b:
            _fail("parallel_tasks", b, f"a divisor of adaptive_n.{key}={v} (windows are whole "
                  "blocks)")


def _validate_meta_options(c: Config) -> None:
    """adaptive_n, meta_steps, meta_ess_min, meta_buffer; completes adaptive_n's defaults and
    resolves meta_buffer (0 -> the largest window) where meta_steps > 1."""
    extended = c.adaptive_n != () or c.meta_steps != 1
    if extended and c.method != "pblrl":
        key = "adaptive_n" if c.adaptive_n != () else "meta_steps"
        _fail(key, getattr(c, key) if key == "meta_steps" else dict(c.adaptive_n),
              f"the default (off) for method {c.method!r}: it is an option of method 'pblrl'")
    n_max = None
    if not isinstance(c.adaptive_n, tuple):
        _fail("adaptive_n", c.adaptive_n, "a mapping {n_min, n_max, n_init, grow, z}, true "
              "(the defaults) or false (off)")
    if c.adaptive_n != ():
        a = dict(c.adaptive_n)
        unknown = sorted(set(a) - set(ADAPTIVE_N_DEFAULTS))
        if unknown:
            _fail(f"adaptive_n.{unknown[0]}", a[unknown[0]],
                  f"keys {sorted(ADAPTIVE_N_DEFAULTS)}")
        a = {**ADAPTIVE_N_DEFAULTS, **a}
        for key in ("n_min", "n_max"):
            if not _is_int(a[key]) or a[key] < 1:
                _fail(f"adaptive_n.{key}", a[key], "an integer >= 1")
        if a["n_max"] < a["n_min"]:
            _fail("adaptive_n.n_max", a["n_max"], f"an integer >= n_min={a['n_min']}")
        if a["n_init"] is None:
            a["n_init"] = a["n_min"]
        if not _is_int(a["n_init"]) or not a["n_min"] <= a["n_init"] <= a["n_max"]:
            _fail("adaptive_n.n_init", a["n_init"],
                  f"an integer in [n_min, n_max] = [{a['n_min']}, {a['n_max']}]")
        if not _is_num(a["grow"]) or a["grow"] <= 1:
            _fail("adaptive_n.grow", a["grow"], "a number > 1")
        if not _is_num(a["z"]) or a["z"] < 0:
            _fail("adaptive_n.z", a["z"], "a number >= 0")
        a["grow"], a["z"] = float(a["grow"]), float(a["z"])
        object.__setattr__(c, "adaptive_n", tuple(sorted(a.items())))
        n_max = a["n_max"]
    if not _is_int(c.meta_steps) or c.meta_steps < 1:
        _fail("meta_steps", c.meta_steps, "an integer >= 1")
    if not _is_num(c.meta_ess_min) or not 0 < c.meta_ess_min <= 1:
        _fail("meta_ess_min", c.meta_ess_min, "a number with 0 < meta_ess_min <= 1")
    if not _is_int(c.meta_buffer) or c.meta_buffer < 0:
        _fail("meta_buffer", c.meta_buffer, "an integer >= 0 (0: the largest window)")
    if c.meta_steps > 1:
        need = n_max if n_max is not None else c.N
        if c.meta_buffer == 0:
            object.__setattr__(c, "meta_buffer", need)
        elif c.meta_buffer < need:
            what = f"adaptive_n.n_max={n_max}" if n_max is not None else f"N={c.N}"
            _fail("meta_buffer", c.meta_buffer,
                  f"an integer >= {what} (the window's tasks stored for meta_steps > 1); "
                  "for a sweep over N, set it to the largest N")
