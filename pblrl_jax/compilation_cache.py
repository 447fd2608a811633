"""JAX's persistent compilation cache for the `pblrl` command."""

from __future__ import annotations

import os
from typing import Optional

CACHE_ENV = "PBLRL_JAX_CACHE"
DEFAULT_CACHE_DIR = "~/.cache/pblrl-jax/jax"
_CACHE_OFF = ("", "0", "off", "none", "false", "no")


def setup(cache_dir: Optional[str] = None) -> Optional[str]:
    """Turns on JAX's persistent compilation cache; returns its directory (None when off).

    The directory is `cache_dir`, else $PBLRL_JAX_CACHE, else ~/.cache/pblrl-jax/jax; the
    value "off" (or "", "0", "none") switches the cache off.
    """
    import jax

    if cache_dir is None:
        cache_dir = os.environ.get(CACHE_ENV, DEFAULT_CACHE_DIR)
    if cache_dir.strip().lower() in _CACHE_OFF:
        return None
    path = os.path.abspath(os.path.expanduser(cache_dir))
    os.makedirs(path, exist_ok=True)
    if jax.config.jax_compilation_cache_dir not in (None, "", path):
        try:  # another directory was in use in this process: start over with the new one
            from jax._src import compilation_cache as _cc

            _cc.reset_cache()
        except Exception:  # pragma: no cover - private API
            pass
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return path
