"""Lifelong methods, each an (init, task_step) pair over its own state pytree.

`init(ctx, cfg, key) -> state`; `task_step(ctx, state, key, env_params, task_index, cfg)
-> (state, metrics)`, metrics a dict of arrays for one task. `cfg` is the run's `Config` pytree
(traced hyper-parameters as tracers, static fields as Python values).
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Callable

from pblrl_jax.methods import maml, pblrl, single_task
from pblrl_jax.methods.common import MethodContext

REGISTRY = {"pblrl": pblrl, "single_task": single_task, "maml": maml}


@dataclasses.dataclass(frozen=True, eq=False)
class Method:
    init: Callable
    task_step: Callable


def names() -> list[str]:
    return list(REGISTRY)


def make(name: str, ctx: MethodContext) -> Method:
    if name not in REGISTRY:
        raise ValueError(f"method={name!r} is invalid: allowed one of {names()}")
    mod = REGISTRY[name]
    return Method(init=partial(mod.init, ctx), task_step=partial(mod.task_step, ctx))
