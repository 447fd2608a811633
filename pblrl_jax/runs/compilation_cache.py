"""JAX's persistent compilation cache for the `pblrl` command."""

from __future__ import annotations

import os
import sys
import tempfile
from typing import Optional

CACHE_ENV = "PBLRL_JAX_CACHE"
DEFAULT_CACHE_DIR = "~/.cache/pblrl-jax/jax"
_CACHE_OFF = ("", "0", "off", "none", "false", "no")


def _unusable(path: str) -> Optional[str]:
    """Why `path` cannot hold the cache (None when it can): created if missing, then written
    to once. A real write, not os.access, which says yes to root on a read-only mount."""
    try:
        os.makedirs(path, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".pblrl-probe-", dir=path)
        os.close(fd)
        os.remove(probe)
    except OSError as e:
        return e.strerror or str(e)
    return None


def setup(cache_dir: Optional[str] = None) -> Optional[str]:
    """Turns on JAX's persistent compilation cache; returns its directory (None when off).

    The directory is `cache_dir`, else $PBLRL_JAX_CACHE, else ~/.cache/pblrl-jax/jax; the
    value "off" (or "", "0", "none") switches the cache off. A directory that cannot be
    created or written (a read-only HOME, a path under a file) is not an error: the cache is
    a speed-up, so one warning line goes to stderr and the run compiles uncached.
    """
    import jax

    if cache_dir is None:
        cache_dir = os.environ.get(CACHE_ENV, DEFAULT_CACHE_DIR)
    if cache_dir.strip().lower() in _CACHE_OFF:
        return None
    path = os.path.abspath(os.path.expanduser(cache_dir))
    why = _unusable(path)
    if why is not None:
        print(f"pblrl: warning: compilation cache {path} is not usable ({why}); compiling "
              f"without a persistent cache (set {CACHE_ENV} or --cache-dir to a writable "
              "directory, or 'off')", file=sys.stderr, flush=True)
        if jax.config.jax_compilation_cache_dir:  # one set earlier in this process: stop it
            _reset()
            jax.config.update("jax_compilation_cache_dir", None)
        return None
    if jax.config.jax_compilation_cache_dir not in (None, "", path):
        _reset()  # another directory was in use in this process: start over with the new one
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return path


def _reset() -> None:
    try:
        from jax._src import compilation_cache as _cc

        _cc.reset_cache()
    except Exception:  # pragma: no cover - private API
        pass
