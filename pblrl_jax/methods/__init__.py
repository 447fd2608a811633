"""Lifelong methods, each an (init, task_step) pair over its own state pytree.

`init(ctx, cfg, key) -> state`; `task_step(ctx, state, key, env_params, task_index, cfg)
-> (state, metrics)`, metrics a dict of arrays for one task. `cfg` is the run's `Config` pytree
(traced hyper-parameters as tracers, static fields as Python values).

`register_method(name, init, task_step)` adds a user's own method (docs/EXTENDING.md): it then
runs through the same loop, CLI, checkpoints and plots. Metrics it must return per task:
`finetune_returns` and/or `cost_returns` (f32[E], the task's episode returns) and `steps`
(i32[], env steps taken); `is_meta` (bool[]) and the bound keys of `metrics.META_KEYS` are
optional (no meta update, no bounds).

A method may also split its step as `task_work(ctx, state, key, env_params, task_index, cfg)
-> work` (the expensive part, reading only state that is fixed within a window) and
`task_fold(ctx, state, work, task_index, cfg) -> (state, metrics)` (cheap, sequential), with
task_step = fold(work(...)). Then `parallel_tasks: B` runs blocks of B tasks' work vmapped
(`loop.make_train`); the built-in methods all do.
"""

from __future__ import annotations

import dataclasses
import types
from functools import partial
from typing import Callable, Optional

from pblrl_jax.methods import maml, pblrl, single_task
from pblrl_jax.methods.common import MethodContext

REGISTRY = {"pblrl": pblrl, "single_task": single_task, "maml": maml}


@dataclasses.dataclass(frozen=True, eq=False)
class Method:
    init: Callable
    task_step: Callable
    task_work: Optional[Callable] = None  # None: the method cannot run parallel_tasks
    task_fold: Optional[Callable] = None


BUILTIN = tuple(REGISTRY)
# The built-in methods that read N (a meta update every N tasks): labels and headers name N for
# these only (single-task ignores it; a plug-in's use of it is unknown).
USES_N = ("pblrl", "maml")


def names() -> list[str]:
    return list(REGISTRY)


def register_method(name: str, init: Callable, task_step: Callable,
                    overwrite: bool = False, task_work: Optional[Callable] = None,
                    task_fold: Optional[Callable] = None) -> None:
    """Adds method `name` as an (init, task_step) pair with the signatures of the module doc
    (and, optionally, its (task_work, task_fold) split, for `parallel_tasks`).

    Refuses a taken name (a built-in one always) unless `overwrite` for a user's own."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"method name {name!r} is invalid: allowed a non-empty string")
    if not callable(init) or not callable(task_step):
        raise ValueError(f"method {name!r}: init and task_step must be callables")
    if (task_work is None) != (task_fold is None) or not all(
            f is None or callable(f) for f in (task_work, task_fold)):
        raise ValueError(f"method {name!r}: give both task_work and task_fold (callables) "
                         "or neither")
    if name in BUILTIN or (name in REGISTRY and not overwrite):
        raise ValueError(f"method {name!r} is registered already"
                         + ("" if name in BUILTIN else " (overwrite=True replaces it)"))
    REGISTRY[name] = types.SimpleNamespace(init=init, task_step=task_step, task_work=task_work,
                                           task_fold=task_fold)


def supports_parallel_tasks(name: str) -> bool:
    """Whether method `name` has the (task_work, task_fold) split."""
    return getattr(REGISTRY.get(name), "task_work", None) is not None


def make(name: str, ctx: MethodContext) -> Method:
    if name not in REGISTRY:
        raise ValueError(f"method={name!r} is invalid: allowed one of {names()}")
    mod = REGISTRY[name]
    work, fold = getattr(mod, "task_work", None), getattr(mod, "task_fold", None)
    return Method(init=partial(mod.init, ctx), task_step=partial(mod.task_step, ctx),
                  task_work=None if work is None else partial(work, ctx),
                  task_fold=None if fold is None else partial(fold, ctx))
