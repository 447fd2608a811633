"""The lifelong loop: determinism, chunking, and vmapped seeds."""

import jax.numpy as jnp
import numpy as np
import pytest

from pblrl_jax.runs import experiment
from pblrl_jax.core.config import Config
from pblrl_jax.core.loop import make_train
from conftest import TINY_CONFIG  # noqa: E402

TINY = TINY_CONFIG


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


# Window-parallel tasks (`parallel_tasks`): the same tasks, keys and learning as one at a time.
PARALLEL_CASES = [
    ("pblrl", dict(N=4), 2),
    ("pblrl", dict(N=4, grad_reduction="sum", meta_optimizer="sgd", beta=1e-3), 4),
    ("pblrl", dict(N=4, adaptive_n={"n_min": 2, "n_max": 8, "n_init": 4, "z": 0.5}), 2),
    ("pblrl", dict(N=4, meta_steps=3, beta=3e-4), 2),
    ("single_task", dict(N=4), 3),
    ("maml", dict(N=4), 2),
]


@pytest.mark.parametrize("method,kw,block", PARALLEL_CASES)
def test_parallel_tasks_equal_the_sequential_loop(method, kw, block):
    """Blocks of B tasks run vmapped give every task the env params of the sequential loop (bit
    for bit: the same keys) and the same metrics up to float rounding; for the adaptive rule,
    windows stay whole blocks."""
    seq = TINY.replace(method=method, **kw)
    par = seq.replace(parallel_tasks=block)
    n = 12
    a = experiment.run(seq, n_seeds=2, n_tasks=n, chunk_size=n).metrics
    b = experiment.run(par, n_seeds=2, n_tasks=n, chunk_size=6 if block != 4 else 4).metrics
    assert a.keys() == b.keys()
    np.testing.assert_array_equal(a["task_param"], b["task_param"])
    np.testing.assert_array_equal(a["is_meta"], b["is_meta"])
    for k in a:
        np.testing.assert_allclose(np.asarray(a[k], np.float64), np.asarray(b[k], np.float64),
                                   rtol=2e-4, atol=2e-5, err_msg=k)
    if "window_n" in b:
        assert np.all(b["window_n"][b["is_meta"]] % block == 0)


@pytest.mark.parametrize("kw,needle", [
    (dict(parallel_tasks=0), "parallel_tasks=0 is invalid: allowed an integer >= 1"),
    (dict(parallel_tasks=3), "parallel_tasks=3 is invalid: allowed a divisor of N=2"),
    (dict(parallel_tasks=2, method="maml", maml_estimator="dice"), "with maml_estimator 'dice'"),
    (dict(parallel_tasks=2, adaptive_n={"n_min": 2, "n_max": 9}), "adaptive_n.n_max=9"),
])
def test_bad_parallel_tasks_are_named(kw, needle):
    with pytest.raises(ValueError) as e:
        TINY.replace(**kw)
    assert needle in str(e.value)


def test_parallel_chunks_must_be_whole_blocks():
    with pytest.raises(ValueError, match="chunk_size=3 must be a multiple of parallel_tasks=2"):
        experiment.run(TINY.replace(parallel_tasks=2), n_seeds=1, n_tasks=6, chunk_size=3)


@pytest.mark.parametrize("kw", [
    {},  # the default: flax's initialisation of CartPole's policy
    dict(init="authors", method="maml"),
    dict(env="lunarlander-goal", init_std=0.3, meta_steps=3, adaptive_n=True),
    dict(env="swimmer-vel", env_kwargs={"backend": "mujoco"}, method="single_task"),
])
def test_init_compiled_at_its_level_gives_the_default_levels_bits(kw):
    """The init program is compiled at LLVM level 1 (`loop.INIT_COMPILER_OPTIONS`: a fraction
    of the compile) because its bits equal the default level's; the same program nested in
    another jit is compiled at the default level."""
    import jax

    trainer = make_train(Config.create(**kw))
    ids = jnp.arange(5)
    level_1, level_3 = trainer.init(ids), jax.jit(trainer.init)(ids)
    for a, b in zip(jax.tree.leaves(level_1), jax.tree.leaves(level_3)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
