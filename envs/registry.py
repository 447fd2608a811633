"""Task-family registry, a plain table: name -> factory ("module:function", imported on first
use, so MuJoCo loads only for Swimmer-Vel).

A factory is `f(max_steps=300, **task_kwargs) -> TaskFamily`; its signature holds the task
arguments' defaults (the only place they are written) and its body checks their values.
"""

from __future__ import annotations

import importlib
import inspect
from typing import Any, Callable

from envs.family import TaskFamily

FAMILIES: dict[str, str] = {
    "cartpole-goal": "envs.cartpole:cartpole_goal",
    "cartpole-mass": "envs.cartpole:cartpole_mass",
    "lunarlander": "envs.lunarlander:lunarlander",
    "lunarlander-goal": "envs.lunarlander:lunarlander_goal",
    "swimmer-vel": "envs.swimmer:swimmer_vel",
}


def names() -> list[str]:
    """The registered task-family names."""
    return sorted(FAMILIES)


def factory(name: str) -> Callable[..., TaskFamily]:
    if name not in FAMILIES:
        raise ValueError(f"env={name!r} is invalid: allowed one of {names()}")
    module, fn = FAMILIES[name].split(":")
    return getattr(importlib.import_module(module), fn)


def task_kwargs(name: str) -> dict:
    """The task arguments `name` accepts, with their defaults (read off its factory)."""
    params = inspect.signature(factory(name)).parameters
    return {k: p.default for k, p in params.items() if k != "max_steps"}


def make(name: str, max_steps: int = 300, **task_kw: Any) -> TaskFamily:
    """Builds the task family `name`.

    Args:
      name: one of `names()`.
      max_steps: episode horizon; also sets the declared return bounds.
      **task_kw: task-distribution arguments (see `task_kwargs(name)`); missing ones take the
        factory's defaults.
    """
    f = factory(name)
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        raise ValueError(f"max_steps={max_steps!r} is invalid: allowed an integer >= 1")
    allowed = task_kwargs(name)
    unknown = sorted(set(task_kw) - set(allowed))
    if unknown:
        raise ValueError(f"env {name!r}: unknown task argument(s) {unknown}; allowed: "
                         f"{sorted(allowed)}")
    return f(max_steps=max_steps, **task_kw)
