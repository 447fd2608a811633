"""pblrl-jax: PAC-Bayes Lifelong RL as one jit-compiled JAX function (scan over tasks, vmap over
seeds). The public face; everything else lives in the layers below, whose imports point one way:

    commands/, cli.py  ->  runs/, analysis/, viz/  ->  core/  ->  envs/

    from pblrl_jax import Config, run, save
    res = run(Config(env="cartpole-goal", N=50), n_seeds=10, n_tasks=2000)
    save(res, "runs/demo")                     # a run directory `pblrl info / plot / certify` read

Names resolve on first use, so `import pblrl_jax` stays cheap; the pre-layout module paths
(`pblrl_jax.config`, `pblrl_jax.experiment`, ...) still import, as deprecated aliases.
"""

import importlib

from pblrl_jax import legacy_names

_HOMES = {
    "Config": "pblrl_jax.core.config", "PAPER": "pblrl_jax.core.config",
    "make_train": "pblrl_jax.core.loop", "task_returns": "pblrl_jax.core.metrics",
    "register_method": "pblrl_jax.core.methods", "register_family": "envs.registry",
    "run": "pblrl_jax.runs.experiment", "save": "pblrl_jax.runs.experiment",
    "run_sweep": "pblrl_jax.runs.sweep", "certify": "pblrl_jax.analysis.certify",
}
__all__ = sorted(_HOMES)


def __getattr__(name: str):
    if name not in _HOMES:
        raise AttributeError(f"module 'pblrl_jax' has no attribute {name!r}")
    return getattr(importlib.import_module(_HOMES[name]), name)


legacy_names.install()
