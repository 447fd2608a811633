"""All three methods through the same loop on LunarLander-Goal and Swimmer-Vel (~2 min)."""

import numpy as np
import pytest

from pblrl_jax.runs import experiment
from pblrl_jax.core.config import Config

# Swimmer on MuJoCo C for every method (its compile is the cheapest) and on MJX for PB-LRL: the
# two backends step the same model (tests/envs/test_swimmer.py compares them).
ENVS = [("lunarlander-goal", {}), ("swimmer-vel", {"integrator": "euler", "backend": "mujoco"})]
CASES = ([(m, env, kw) for env, kw in ENVS for m in ("pblrl", "single_task", "maml")]
         + [("pblrl", "swimmer-vel", {"integrator": "euler"})])


@pytest.mark.parametrize("method,env,kw", CASES)
def test_method_runs_on_env(env, kw, method):
    c = Config(env=env, env_kwargs=kw, method=method, horizon=30, cost_episodes=2,
               finetune_episodes=2, episodes_per_update=1, N=2)
    res = experiment.run(c, n_seeds=2, n_tasks=2)
    r = experiment.task_returns(res.metrics)
    assert r.shape == (2, 2) and np.isfinite(r).all()
    assert np.isfinite(res.metrics["cost"]).all()
    assert ((res.metrics["cost"] >= 0) & (res.metrics["cost"] <= 1)).all()
    if method != "single_task":
        assert res.metrics["is_meta"][:, 1].all()
