"""All three methods through the same jitted, seed-vmapped loop."""

import numpy as np
import pytest

from pblrl_jax.runs import experiment
from pblrl_jax.core.config import Config

BASE = Config(horizon=25, cost_episodes=2, finetune_episodes=2, episodes_per_update=1, N=2,
              init_std=0.1)


@pytest.mark.parametrize("method", ["single_task", "maml"])
def test_methods_run_with_same_budget(method):
    c = BASE.replace(method=method)
    res = experiment.run(c, n_seeds=2, n_tasks=4, chunk_size=2)
    m = res.metrics
    n_eps = m["cost_returns"].shape[-1] + m["finetune_returns"].shape[-1]
    assert n_eps == c.episodes_per_task == 4
    r = experiment.task_returns(m)
    assert r.shape == (2, 4) and np.isfinite(r).all()
    assert (m["steps"] <= 4 * 25).all()
    if method == "single_task":
        # P_init is never updated: bit-identical before and after the run.
        from pblrl_jax.core.loop import make_train
        init = make_train(c).init(np.arange(2))
        np.testing.assert_array_equal(np.asarray(init.method.dist.mu),
                                      np.asarray(res.state.method.dist.mu))
        np.testing.assert_array_equal(np.asarray(init.method.dist.log_var),
                                      np.asarray(res.state.method.dist.log_var))
        assert not m["is_meta"].any()
    else:
        np.testing.assert_array_equal(m["is_meta"][0], [False, True, False, True])
