"""A user's own modules, imported before an experiment is validated, so that the methods and
task families they register (`methods.register_method`, `envs.registry.register_family`) are
known to `pblrl run`, `resume`, `sweep` and `certify` (docs/EXTENDING.md).

An experiment file names them as `plugins: [my_package.my_methods, ./my_family.py]`: a module
importable from sys.path (PYTHONPATH), or a .py file, relative to the experiment file. A run's
config.yaml keeps them (files as absolute paths), so `pblrl resume` imports them again.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys

_LOADED: dict[str, object] = {}


def resolve(ref: str, base_dir: str) -> str:
    """A module name as it is; a .py path made absolute (relative to `base_dir`)."""
    if ref.endswith(".py") or os.sep in ref:
        return os.path.abspath(os.path.join(base_dir, ref))
    return ref


def load(ref: str) -> object:
    """Imports one plugin (once per process); raises ImportError with the reason."""
    if ref in _LOADED:
        return _LOADED[ref]
    if ref.endswith(".py"):
        if not os.path.isfile(ref):
            raise ImportError(f"no such file {ref}")
        name = "pblrl_plugin_" + os.path.splitext(os.path.basename(ref))[0]
        mod_spec = importlib.util.spec_from_file_location(name, ref)
        module = importlib.util.module_from_spec(mod_spec)
        sys.modules[name] = module
        try:
            mod_spec.loader.exec_module(module)
        except BaseException:
            sys.modules.pop(name, None)
            raise
    else:
        module = importlib.import_module(ref)
    _LOADED[ref] = module
    return module
