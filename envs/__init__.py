"""Lifelong task families with the gymnax API. `envs.make(name, **task_kwargs)`."""

import importlib
import importlib.util
import sys
import types


class _Deferred(types.ModuleType):
    """Stands in for a module until one of its attributes is used, then imports it for real
    (which replaces it in sys.modules) and forwards to it."""

    def __getattr__(self, attr):
        if attr.startswith("__"):
            raise AttributeError(attr)
        name = self.__name__
        if sys.modules.get(name) is self:
            del sys.modules[name]
        real = importlib.import_module(name)
        return getattr(real, attr)


def _defer_import(name: str) -> None:
    """Makes `import name` bind a `_Deferred` stand-in for `name` (if it is installed and not
    imported yet).

    gymnax's package import pulls in every env module, and its Pong, Rooms and Catch modules
    import seaborn (with scipy.stats) and matplotlib.pyplot for rendering only: ~1.5-3 s of
    every start (measured with `python -X importtime`) that nothing here uses. Deferred, they
    still load in full the moment anyone touches them (`pblrl plot` does)."""
    if name in sys.modules or importlib.util.find_spec(name) is None:
        return
    sys.modules[name] = _Deferred(name)


_defer_import("seaborn")
_defer_import("matplotlib.pyplot")

from envs.family import TaskFamily  # noqa: E402
from envs.registry import make, names, task_kwargs  # noqa: E402

__all__ = ["TaskFamily", "make", "names", "task_kwargs"]
