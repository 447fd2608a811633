"""Experiment configuration: one pytree, static structure apart from traced hyper-parameters.

`Config` is a frozen dataclass registered as a pytree, in the manner of rejax. Fields marked
`pytree_node=False` (`_static`) are static: they shape the compiled program (env, horizon,
episode counts, network, optimiser kinds) and live in the pytree's structure. The other fields
(alpha, beta, lam, delta, N, gamma: `RUN_TRACED`) are its leaves: the jitted loop takes the
whole `Config` as an argument, so inside it those are tracers. A method can therefore read only
the static part as Python values, and a sweep is a `vmap` over a `Config` whose leaves are
stacked [G] arrays, one compiled program for the whole grid.

`Config` holds the run-wide fields; what only one method reads is that method's own config,
`Config.options` (a `methods.method.MethodConfig` pytree of the method's class: MAML's
`maml_lr` is a traced leaf of it, `maml_order` a static field). Users write the options flat
(`maml_order: 1`, `--set meta_steps=3`) and `Config.create(**flat)` / `replace` route them.

`validate` is the one validator of the run-wide fields; the method validates its own options
(`MethodConfig.validate`, which may also check the run-wide fields it depends on). Each
allowed-value list lives next to what implements it (methods: `methods.REGISTRY`; optimisers:
`vpg.OPTIMIZERS`; baselines: `vpg.BASELINES`; inits: `methods.common.INITS`; MAML orders:
`methods.maml.ORDERS`; envs and their arguments: `envs.registry` and each family's factory)
and is read from there.

Defaults learn with normalised costs on CartPole (see docs/DESIGN_CHOICES.md); `PAPER` holds the
paper's exact values.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import TYPE_CHECKING, Optional

import jax
import jax.numpy as jnp

from pblrl_jax.core.checks import fail as _fail
from pblrl_jax.core.checks import is_int as _is_int
from pblrl_jax.core.checks import is_num as _is_num

if TYPE_CHECKING:
    from pblrl_jax.core.methods.method import MethodConfig

REDUCTIONS = ("mean", "sum")
DEFAULT_METHOD = "pblrl"


# What a user's value can be (YAML and Python); jax rebuilds Configs with arrays, tracers and
# placeholders of its own.
_USER_TYPES = (int, float, str, bool, type(None), list, tuple, dict)


def _static(default):
    return dataclasses.field(default=default, metadata={"pytree_node": False})


def _pytree(cls):
    """`cls` as a frozen dataclass and a jax pytree: `pytree_node=False` fields are its static
    structure, the others its leaves (jax rebuilds it through `__init__` on unflatten)."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    return jax.tree_util.register_dataclass(
        cls, data_fields=[f.name for f in fields if f.metadata.get("pytree_node", True)],
        meta_fields=[f.name for f in fields if not f.metadata.get("pytree_node", True)])


@_pytree
class Config:
    """One experiment: the run-wide fields plus the method's own config (`options`). Every
    field is documented in docs/CONFIG.md.

    `Config(**fields)` takes the fields themselves (`options` a method's `MethodConfig`, None:
    its defaults). Built flat, as users and stored files write it, it is
    `Config.create(method="maml", maml_order=1)`: a method's option keys
    (`methods.method.MethodConfig.flat_keys`) are routed into `options`; `replace` does the
    same."""

    env: str = _static("cartpole-goal")
    # Task arguments as sorted (key, value) pairs; missing ones take the family's defaults.
    env_kwargs: tuple = _static(())
    method: str = _static(DEFAULT_METHOD)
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
    # How the policy is computed (policy.KERNELS): "closed" ("fast" with the score gradient's
    # backward pass written by hand), "fast" (logistic tanh, inverse-CDF sampling, autodiff; the
    # default before "closed") or "reference" (jnp.tanh, Gumbel-max; every run before the
    # option). Same policy and gradient up to rounding; "reference" another random stream.
    kernels: str = _static("closed")
    # Tasks per parallel block (1: one task at a time). B > 1 runs each block's tasks vmapped
    # from the state at its start (P is fixed within a window); N must be a multiple of B.
    parallel_tasks: int = _static(1)
    # The method's own config (a `MethodConfig` pytree of the method's class: MAML's order and
    # inner step size, PB-LRL's Section-6 options, a plug-in's own); None: its defaults.
    options: Optional[MethodConfig] = None

    def __post_init__(self):
        # jax rebuilds a Config (with array or tracer leaves) on every unflatten: normalise and
        # validate only the user's construction, where the leaves are Python values.
        if not all(isinstance(getattr(self, k), _USER_TYPES) for k in RUN_TRACED):
            return
        if self.options is None:
            object.__setattr__(self, "options", build_options(self.method, None, {}))
        if isinstance(self.env_kwargs, dict):
            from envs.family import freeze  # nested task arguments made hashable

            object.__setattr__(self, "env_kwargs", tuple(sorted(
                (k, freeze(v)) for k, v in self.env_kwargs.items())))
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

    def to_dict(self) -> dict:
        """The flat mapping: every run-wide field and every option of the method under its flat
        key (plain values). What a run stores is `runformat.config_mapping` of it."""
        from envs.family import thaw

        d = {k: getattr(self, k) for k in FIELDS if k != "options"}
        d["env_kwargs"] = {k: thaw(v) for k, v in self.env_kwargs}
        d["hidden"] = list(self.hidden)
        d.update(self.options.to_flat())
        return d

    @classmethod
    def create(cls, **flat) -> "Config":
        """From flat keys, as users and stored files write them: the run-wide fields, and the
        method's option keys (`maml_order=1`, `adaptive_n={...}`) routed into `options`
        (`build_options`: another method's option is refused unless at its default, an unknown
        key refused naming the allowed ones)."""
        fields = {k: flat.pop(k) for k in list(flat) if k in FIELDS}
        fields["options"] = build_options(fields.get("method", DEFAULT_METHOD),
                                          fields.get("options"), flat)
        return cls(**fields)

    @classmethod
    def from_dict(cls, d: dict) -> "Config":
        """From a flat mapping (`to_dict`'s shape, or a stored run's); unknown keys refused."""
        return cls.create(**d)

    def replace(self, **updates) -> "Config":
        """`Config` with fields replaced; flat option keys reach `options`, and a new method
        starts from its own options' defaults."""
        flat = {k: updates.pop(k) for k in list(updates) if k not in FIELDS}
        method = updates.get("method", self.method)
        options = updates.get("options", self.options if method == self.method else None)
        updates["options"] = build_options(method, options, flat) if flat else options
        return dataclasses.replace(self, **updates)

    def static_part(self) -> dict:
        """The static fields, the method's included, by flat key (what a compiled program
        depends on)."""
        traced = set(RUN_TRACED) | set(self.options.traced_keys())
        return {k: v for k, v in self.to_dict().items() if k not in traced}


FIELDS = tuple(f.name for f in dataclasses.fields(Config))
# The run-wide traced fields (the method's own traced fields are leaves of `options`).
RUN_TRACED = tuple(f.name for f in dataclasses.fields(Config)
                   if f.metadata.get("pytree_node", True) and f.name != "options")


def _method_def(name: str):
    """The registered `methods.method.Method` called `name`, or None."""
    from pblrl_jax.core import methods

    return methods.REGISTRY.get(name)


def options_class(method: str) -> type:
    """The config class of method `method` (the empty base for an unknown name, which
    `validate` then refuses by name)."""
    from pblrl_jax.core.methods.method import MethodConfig

    m = _method_def(method)
    return m.options if m is not None else MethodConfig


def traced_keys(method: Optional[str] = None) -> tuple:
    """The flat keys that are pytree leaves (sweepable in one call): the run-wide ones and the
    options' of `method` (of every registered method where None)."""
    from pblrl_jax.core import methods

    names = methods.names() if method is None else [method]
    own = [k for n in names for k in options_class(n).traced_keys()]
    return RUN_TRACED + tuple(dict.fromkeys(own))


def _is_default_of(owner: str, key: str, value) -> bool:
    """Whether `value` is method `owner`'s default for its option `key` (as its config reads
    it: `adaptive_n: false` is off)."""
    cls = options_class(owner)
    try:
        return cls.from_flat({key: value}).to_flat()[key] == cls.defaults()[key]
    except (TypeError, ValueError):
        return False


def build_options(method: str, options, flat: dict):
    """Method `method`'s config: `options` (None: the defaults) with the flat keys `flat` set.

    A key of another method's options is dropped at that method's default (stored flat files
    hold every built-in method's first options) and refused otherwise; an unknown key is
    refused, naming the allowed ones."""
    from pblrl_jax.core import methods

    cls = options_class(method)
    mine, owners = cls.flat_keys(), methods.option_keys()
    clash = sorted(set(mine) & set(FIELDS))
    if clash:
        raise ValueError(f"method {method!r}: its option key(s) {clash} are run-wide config "
                         "keys: allowed other names (MethodConfig.FLAT_PREFIX)")
    unknown = sorted(k for k in flat if k not in mine and k not in owners)
    if unknown:
        allowed = sorted(set(FIELDS) - {"options"} | set(owners))
        raise ValueError(f"unknown config key(s) {unknown}; allowed: {allowed}")
    for k, v in flat.items():
        if k not in mine and not _is_default_of(owners[k], k, v):
            default = options_class(owners[k]).defaults()[k]
            _fail(k, v, f"the default ({default!r}) for method {method!r}: it is an option of "
                 f"method {owners[k]!r}")
    if options is not None and not isinstance(options, cls):
        _fail("options", type(options).__name__, f"a {cls.__name__} (the config of method "
              f"{method!r})")
    base = {} if options is None else options.to_flat()
    return cls.from_flat({**base, **{k: v for k, v in flat.items() if k in mine}})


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


def choices() -> dict:
    """{field: allowed values} for every run-wide field with a fixed set of values."""
    from envs import registry
    from pblrl_jax.core import methods, policy, vpg
    from pblrl_jax.core.methods import common

    return {"env": tuple(registry.names()), "method": tuple(methods.names()),
            "meta_optimizer": tuple(vpg.OPTIMIZERS), "inner_optimizer": tuple(vpg.OPTIMIZERS),
            "grad_reduction": REDUCTIONS, "init": tuple(common.INITS),
            "baseline": vpg.BASELINES, "kernels": policy.KERNELS}


def validate(c: Config) -> None:
    """Checks every field; raises ValueError naming the key, the value and what is allowed.

    Completes `env_kwargs` with the family's defaults and resolves the method's options
    (`MethodConfig.validate`), so a validated config is resolved.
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
    if c.finetune_episodes % c.episodes_per_update:
        _fail("finetune_episodes", c.finetune_episodes,
              f"a multiple of episodes_per_update={c.episodes_per_update}")
    if not _is_int(c.seed) or c.seed < 0:
        _fail("seed", c.seed, "an integer >= 0")
    if not c.hidden or not all(_is_int(h) and h >= 1 for h in c.hidden):
        _fail("hidden", list(c.hidden), "a non-empty list of positive integers")
    if not _is_int(c.N) or c.N < 1:
        _fail("N", c.N, "an integer >= 1")
    for key in ("alpha", "beta", "init_std"):
        v = getattr(c, key)
        if not _is_num(v) or v <= 0:
            _fail(key, v, "a finite number > 0")
    if not _is_num(c.delta) or not 0 < c.delta < 1:
        _fail("delta", c.delta, "a number with 0 < delta < 1")
    if not _is_num(c.lam) or not 0 <= c.lam <= 1:
        _fail("lam", c.lam, "a number with 0 <= lam <= 1")
    if not _is_num(c.gamma) or not 0 < c.gamma <= 1:
        _fail("gamma", c.gamma, "a number with 0 < gamma <= 1")
    _validate_options(c)
    _validate_parallel_tasks(c)


def _validate_options(c: Config) -> None:
    """The method's own config: of the method's class, checked and resolved by the method."""
    cls = options_class(c.method)
    if type(c.options) is not cls:
        _fail("options", type(c.options).__name__,
              f"a {cls.__name__} (the config of method {c.method!r})")
    object.__setattr__(c, "options", c.options.validate(c))


def _validate_parallel_tasks(c: Config) -> None:
    """parallel_tasks B: an integer >= 1; for B > 1 the method has the (task_work, task_fold)
    split and every window is a whole number of blocks (`MethodConfig.block_multiples`: N, or
    adaptive_n's n_min, n_max, n_init); whether a block's tasks are independent of each other
    is the method's own check (MAML's `dice`, in its `validate`)."""
    b = c.parallel_tasks
    if not _is_int(b) or b < 1:
        _fail("parallel_tasks", b, "an integer >= 1 (tasks per parallel block)")
    if b == 1:
        return
    method = _method_def(c.method)
    if not method.parallel:
        _fail("parallel_tasks", b, f"1 for method {c.method!r} (it has no task_work/task_fold "
              "split, docs/EXTENDING.md)")
    if not method.uses_window:
        return
    for key, v in c.options.block_multiples(c).items():
        if v % b:
            _fail("parallel_tasks", b, f"a divisor of {key}={v} (a window is a whole number "
                  "of blocks)")


# Every flat key that is a pytree leaf for some built-in method (what `pblrl sweep --grid`
# may name); `traced_keys(method)` is one method's.
TRACED = traced_keys()


def untraced(keys) -> list:
    """The keys of `keys` that are no traced field (`TRACED`): what one vmapped call cannot
    sweep (the one test `pblrl sweep`, its --grid and `sweep.grid_points` apply)."""
    return [k for k in keys if k not in TRACED]


def grid_product(axes: dict) -> list[dict]:
    """{key: [values]} -> its points [{key: value}], the product with the last key varying
    fastest (every grid of a sweep block, --grid and `sweep.grid_points`)."""
    return [dict(zip(axes, vals)) for vals in itertools.product(*axes.values())]
