"""Fixtures shared by the CLI test modules."""

import os

import pytest
import yaml

from pblrl_jax.core.config import Config
from pblrl_jax.runs import compilation_cache

# The tiny run of the CLI tests, as an experiment file's mapping (2 seeds x 8 tasks, N = 2,
# 20-step episodes): compiles in seconds; a module that needs more says what differs, e.g.
# `dict(TINY, seeds=4)`. TINY_CONFIG is the Python API's tiny Config, the same way.
TINY = {
    "env": "cartpole-goal", "env_kwargs": {"s": 0.1}, "method": "pblrl", "N": 2,
    "seeds": 2, "tasks": 8, "chunk": 2, "checkpoint_every": 4, "horizon": 20,
    "episodes": {"cost": 2, "finetune": 2, "per_update": 2},
}

TINY_CONFIG = Config(horizon=30, cost_episodes=2, finetune_episodes=2, episodes_per_update=1,
                     N=2, init_std=0.1)

# Runs the CLI in a subprocess, sleeping after each metrics chunk so a signal can land mid-run.
SLOW_CLI = """
import sys, time
import pblrl_jax.runs.metrics_store as r
_write = r.write_chunk
def slow(*a):
    out = _write(*a)
    time.sleep(float(sys.argv[1]))
    return out
r.write_chunk = slow
from pblrl_jax.cli import main
sys.exit(main(sys.argv[2:]))
"""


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


@pytest.fixture(scope="module")
def tiny_yaml(tmp_path_factory):
    """The path of an experiment file holding TINY (one per test module)."""
    p = tmp_path_factory.mktemp("cfg") / "tiny.yaml"
    p.write_text(yaml.safe_dump(TINY))
    return str(p)
