"""The lifelong loop: determinism, chunking, and vmapped seeds."""

import jax.numpy as jnp
import numpy as np
import pytest

from pblrl_jax import experiment
from pblrl_jax.config import Config
from pblrl_jax.loop import make_train

TINY = Config(horizon=30, cost_episodes=2, finetune_episodes=2, episodes_per_update=1, N=2,
              init_std=0.1)


@pytest.fixture(scope="module")
def trainer():
    return make_train(TINY)


@pytest.fixture(scope="module")
def reference(trainer):
    return experiment.run(TINY, n_seeds=3, n_tasks=6, trainer=trainer)


def _assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_same_config_and_key_bit_identical(trainer, reference):
    again = experiment.run(TINY, n_seeds=3, n_tasks=6, trainer=trainer)
    _assert_same(reference.metrics, again.metrics)


def test_chunked_equals_unchunked(trainer, reference):
    chunked = experiment.run(TINY, n_seeds=3, n_tasks=6, chunk_size=4, trainer=trainer)
    _assert_same(reference.metrics, chunked.metrics)


def test_vmapped_seeds_agree_with_single_seed_runs(trainer, reference):
    for sid in (0, 2):
        single = experiment.run(TINY, n_seeds=1, n_tasks=6, trainer=trainer, seed_ids=[sid])
        for k, v in reference.metrics.items():
            np.testing.assert_allclose(single.metrics[k][0], v[sid], rtol=1e-5, atol=1e-6,
                                       err_msg=k)


def test_metrics_shapes_and_meta_updates(reference):
    m = reference.metrics
    assert m["cost_returns"].shape == (3, 6, 2) and m["finetune_returns"].shape == (3, 6, 2)
    np.testing.assert_array_equal(m["is_meta"][0], [False, True] * 3)
    meta = m["is_meta"]
    assert np.isnan(m["bound_sqrt"][~meta]).all() and np.isfinite(m["bound_sqrt"][meta]).all()
    assert (m["bound_klinv"][meta] <= m["bound_sqrt"][meta] + 1e-6).all()
    # The window's cost is the mean of its tasks' costs.
    np.testing.assert_allclose(m["window_cost"][:, 1], m["cost"][:, :2].mean(1), rtol=1e-5)
    # The first window's P is the initial one, equal to the prior: KL is 0.
    np.testing.assert_allclose(m["kl"][:, 1], 0.0, atol=1e-6)
    # Steps taken agree with the recorded returns' episode lengths bound.
    assert (m["steps"] <= 4 * 30).all() and (m["steps"] >= 4).all()


def test_seeds_differ_and_summary(reference):
    r = experiment.task_returns(reference.metrics)
    assert not np.array_equal(r[0], r[1])
    s = experiment.summarize(reference)
    assert s["env_steps_budget"] == 3 * 6 * 4 * 30
    assert s["env_steps_taken"] == int(reference.metrics["steps"].sum())


def test_bad_run_arguments():
    with pytest.raises(ValueError, match="n_seeds=0"):
        experiment.run(TINY, n_seeds=0, n_tasks=3)
    with pytest.raises(ValueError, match="chunk_size=0"):
        experiment.run(TINY, n_seeds=1, n_tasks=3, chunk_size=0)
