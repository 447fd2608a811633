"""Lifelong methods, each an (init, task_step) pair over its own state pytree.

`init(ctx, key) -> state`; `task_step(ctx, state, key, env_params, task_index, hyper)
-> (state, metrics)`, metrics a dict of arrays for one task.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Callable

from pblrl_jax.methods import maml, pblrl, single_task
from pblrl_jax.methods.common import MethodContext


@dataclasses.dataclass(frozen=True, eq=False)
class Method:
    init: Callable
    task_step: Callable


_MODULES = {"pblrl": pblrl, "single_task": single_task, "maml": maml}


def make(ctx: MethodContext) -> Method:
    name = ctx.config.method
    if name not in _MODULES:
        raise ValueError(f"method={name!r} is not available; allowed: {sorted(_MODULES)}")
    mod = _MODULES[name]
    return Method(init=partial(mod.init, ctx), task_step=partial(mod.task_step, ctx))
