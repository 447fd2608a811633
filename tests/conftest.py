"""Fixtures shared by the CLI test modules."""

import os

import pytest

from pblrl_jax import compilation_cache


@pytest.fixture(scope="module")
def env(request, tmp_path_factory):
    """The environment of CLI subprocesses: a compilation cache shared by the module's runs
    (and later sessions), also set for in-process `cli.main` calls."""
    try:
        cache = str(request.config.cache.mkdir("pblrl_jax_compilation_cache"))
    except Exception:  # cacheprovider disabled
        cache = str(tmp_path_factory.mktemp("jax_cache"))
    old = os.environ.get(compilation_cache.CACHE_ENV)
    os.environ[compilation_cache.CACHE_ENV] = cache
    yield dict(os.environ)
    if old is None:
        os.environ.pop(compilation_cache.CACHE_ENV, None)
    else:
        os.environ[compilation_cache.CACHE_ENV] = old
