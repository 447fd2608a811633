"""Task-family registry, a plain table: name -> factory ("module:function", imported on first
use, so MuJoCo loads only for the MuJoCo families).

A factory is `f(max_steps=300, **task_kwargs) -> TaskFamily`; its signature holds the task
arguments' defaults (the only place they are written) and its body checks their values.
`gymnax/<id>` names any gymnax environment as a family drawn from the config
(`envs/gymnax_family.py`), `brax/<name>` a brax one (`envs/brax_family.py`);
`register_family(name, factory)` adds a user's own (docs/EXTENDING.md).
"""

from __future__ import annotations

import functools
import importlib
import inspect
from typing import Any, Callable, Union

from envs.family import TaskFamily

FAMILIES: dict[str, Union[str, Callable[..., TaskFamily]]] = {
    "cartpole-goal": "envs.cartpole:cartpole_goal",
    "cartpole-mass": "envs.cartpole:cartpole_mass",
    "lunarlander": "envs.lunarlander:lunarlander",
    "lunarlander-goal": "envs.lunarlander:lunarlander_goal",
    "swimmer-vel": "envs.swimmer:swimmer_vel",
    "halfcheetah-vel": "envs.locomotion:halfcheetah_vel",
    "halfcheetah-dir": "envs.locomotion:halfcheetah_dir",
    "ant-dir": "envs.locomotion:ant_dir",
    "ant-goal": "envs.locomotion:ant_goal",
}


GYMNAX_PREFIX = "gymnax/"
BRAX_PREFIX = "brax/"
PREFIXES = (GYMNAX_PREFIX, BRAX_PREFIX)


def names() -> list[str]:
    """The registered task-family names in registration order, the built-in ones first in the
    table's order (plus any `gymnax/<id>` or `brax/<name>`, see `is_known`)."""
    return list(FAMILIES)


def is_known(name: str) -> bool:
    return name in FAMILIES or (isinstance(name, str) and name.startswith(PREFIXES))


def register_family(name: str, factory: Callable[..., TaskFamily],
                    overwrite: bool = False) -> None:
    """Adds a task family: `factory(max_steps=300, **task_kwargs) -> TaskFamily`, its
    signature holding the task arguments' defaults. Refuses a taken name unless `overwrite`."""
    if not isinstance(name, str) or not name or name.startswith(PREFIXES):
        raise ValueError(f"family name {name!r} is invalid: allowed a non-empty string not "
                         f"starting with {' or '.join(map(repr, PREFIXES))}")
    if not callable(factory):
        raise ValueError(f"family {name!r}: factory {factory!r} is not callable")
    if "max_steps" not in inspect.signature(factory).parameters:
        raise ValueError(f"family {name!r}: its factory must take max_steps")
    if name in FAMILIES and not overwrite:
        raise ValueError(f"family {name!r} is registered already (overwrite=True replaces it)")
    FAMILIES[name] = factory


def factory(name: str) -> Callable[..., TaskFamily]:
    if isinstance(name, str) and name.startswith(GYMNAX_PREFIX):
        from envs.gymnax_family import gymnax_family

        return functools.partial(gymnax_family, name[len(GYMNAX_PREFIX):])
    if isinstance(name, str) and name.startswith(BRAX_PREFIX):
        from envs.brax_family import brax_family

        return functools.partial(brax_family, name[len(BRAX_PREFIX):])
    if name not in FAMILIES:
        raise ValueError(f"env={name!r} is invalid: allowed one of {names()}, "
                         f"{GYMNAX_PREFIX}<id> for a gymnax environment or {BRAX_PREFIX}<name> "
                         f"for a brax one")
    target = FAMILIES[name]
    if callable(target):
        return target
    module, fn = target.split(":")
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
