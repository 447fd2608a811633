"""Lifelong methods: the registry of `methods.method.Method` definitions, by name.

Each method module defines its `METHOD`: its own config class (`Config.options` is one), its
capability flags (`has_bound`, `uses_window`, `parallel`) and its functions
`init(ctx, cfg, key) -> state` and `task_step(ctx, state, key, env_params, task_index, cfg)
-> (state, metrics)`, metrics a dict of arrays for one task; `cfg` is the run's `Config` pytree
(traced hyper-parameters as tracers, static fields as Python values).

`register_method(name, init, task_step, options=...)` adds a user's own method
(docs/EXTENDING.md): it then runs through the same loop, CLI, checkpoints and plots, with its
own hyper-parameters (its `MethodConfig` subclass) read from the same YAML and `--set` keys.
Metrics it must return per task: `finetune_returns` and/or `cost_returns` (f32[E], the task's
episode returns) and `steps` (i32[], env steps taken); `is_meta` (bool[]) and the bound keys of
`metrics.META_KEYS` are optional (no meta update, no bounds).

A method may also split its step as `task_work(ctx, state, key, env_params, task_index, cfg)
-> work` (the expensive part, reading only state that is fixed within a window) and
`task_fold(ctx, state, work, task_index, cfg) -> (state, metrics)` (cheap, sequential), with
task_step = fold(work(...)). Then `parallel_tasks: B` runs blocks of B tasks' work vmapped
(`loop.make_train`); the built-in methods all do.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Callable, Optional

from pblrl_jax.core.methods import maml, pblrl, single_task
from pblrl_jax.core.methods.common import MethodContext
from pblrl_jax.core.methods.method import Method, MethodConfig

REGISTRY: dict[str, Method] = {m.name: m for m in (pblrl.METHOD, single_task.METHOD,
                                                   maml.METHOD)}
BUILTIN = tuple(REGISTRY)


@dataclasses.dataclass(frozen=True, eq=False)
class BoundMethod:
    """A method's functions with its `MethodContext` bound (what the loop calls)."""

    init: Callable
    task_step: Callable
    task_work: Optional[Callable] = None  # None: the method cannot run parallel_tasks
    task_fold: Optional[Callable] = None


def names() -> list[str]:
    return list(REGISTRY)


def get(name: str) -> Method:
    """The method called `name`; ValueError naming the allowed ones otherwise."""
    if name not in REGISTRY:
        raise ValueError(f"method={name!r} is invalid: allowed one of {names()}")
    return REGISTRY[name]


def register_method(name: str, init: Callable, task_step: Callable,
                    overwrite: bool = False, task_work: Optional[Callable] = None,
                    task_fold: Optional[Callable] = None, options: type = MethodConfig,
                    has_bound: bool = False, uses_window: bool = False) -> None:
    """Adds method `name` as an (init, task_step) pair with the signatures of the module doc
    (and, optionally, its (task_work, task_fold) split, for `parallel_tasks`), with its own
    config class `options` (a `MethodConfig` subclass whose flat keys no other method's
    options hold; `config` refuses one that is a run-wide key) and capability flags.

    Refuses a taken name (a built-in one always) unless `overwrite` for a user's own."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"method name {name!r} is invalid: allowed a non-empty string")
    if not callable(init) or not callable(task_step):
        raise ValueError(f"method {name!r}: init and task_step must be callables")
    if (task_work is None) != (task_fold is None) or not all(
            f is None or callable(f) for f in (task_work, task_fold)):
        raise ValueError(f"method {name!r}: give both task_work and task_fold (callables) "
                         "or neither")
    if not (isinstance(options, type) and issubclass(options, MethodConfig)):
        raise ValueError(f"method {name!r}: options={options!r} is invalid: allowed a "
                         "subclass of pblrl_jax.core.methods.method.MethodConfig")
    if name in BUILTIN or (name in REGISTRY and not overwrite):
        raise ValueError(f"method {name!r} is registered already"
                         + ("" if name in BUILTIN else " (overwrite=True replaces it)"))
    taken = {k: n for k, n in option_keys().items() if n != name}
    for key in options.flat_keys():
        if key in taken:
            raise ValueError(f"method {name!r}: option key {key!r} is taken by method "
                             f"{taken[key]!r}'s options")
    REGISTRY[name] = Method(name=name, init=init, task_step=task_step, options=options,
                            task_work=task_work, task_fold=task_fold, has_bound=has_bound,
                            uses_window=uses_window)


def option_keys() -> dict:
    """{flat key: method name} of every registered method's options."""
    return {k: name for name, m in REGISTRY.items() for k in m.options.flat_keys()}


def uses_window(name: str) -> bool:
    """Whether method `name` is registered and reads N (labels name N for it only)."""
    return name in REGISTRY and REGISTRY[name].uses_window


def make(name: str, ctx: MethodContext) -> BoundMethod:
    m = get(name)
    return BoundMethod(init=partial(m.init, ctx), task_step=partial(m.task_step, ctx),
                       task_work=None if m.task_work is None else partial(m.task_work, ctx),
                       task_fold=None if m.task_fold is None else partial(m.task_fold, ctx))
