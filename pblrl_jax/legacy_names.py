"""The module paths of the flat layout (`pblrl_jax.config`, `pblrl_jax.yaml_config`, ...) as
deprecated aliases of their homes in the layer folders: importing one warns once and gives the
very module object of its new path (so a monkeypatch through either name reaches the same code).
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import types
import warnings

_LAYER = {
    "core": "config checks loop policy rollout vpg costs distributions bounds metrics intervals "
            "methods",
    "runs": "rundir runformat checkpoint driver experiment sweep footprint tracking devices "
            "compilation_cache plugins errors",
    "analysis": "certify",
    "viz": "plotting render frames export",
}
MOVED = {f"pblrl_jax.{m}": f"pblrl_jax.{layer}.{m}" for layer, ms in _LAYER.items()
         for m in ms.split()}
MOVED["pblrl_jax.yaml_config"] = "pblrl_jax.runs.experiment_file"


def new_name(old: str) -> str | None:
    """The home of a pre-layout module path (submodules included), or None."""
    for prefix, home in MOVED.items():
        if old == prefix or old.startswith(prefix + "."):
            return home + old[len(prefix):]
    return None


class _CallableModule(types.ModuleType):
    """`pblrl_jax.certify` is the face's function; once the old module path of the same name
    is imported (which rebinds the attribute to the module), the module calls through to it."""

    def __call__(self, *args, **kwargs):
        return self.certify(*args, **kwargs)


class _Alias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def __init__(self):
        self._specs = {}

    def find_spec(self, fullname, path=None, target=None):
        home = new_name(fullname)
        return None if home is None else importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec):
        home = new_name(spec.name)
        warnings.warn(f"{spec.name} moved to {home}; the old path is a deprecated alias",
                      DeprecationWarning, stacklevel=2)
        module = importlib.import_module(home)
        if spec.name == "pblrl_jax.certify":
            module.__class__ = _CallableModule
        self._specs[id(module)] = module.__spec__
        return module

    def exec_module(self, module):
        # Already executed under its new name; the import system replaced its __spec__.
        module.__spec__ = self._specs.pop(id(module))


def install() -> None:
    if not any(isinstance(f, _Alias) for f in sys.meta_path):
        sys.meta_path.insert(0, _Alias())
