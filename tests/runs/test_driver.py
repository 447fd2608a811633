"""The chunk driver: seed groups run side by side give the metrics and state of one call, up to
float rounding (XLA vectorises float functions differently at different batch widths)."""

import jax
import numpy as np
import pytest

from pblrl_jax.runs import driver
from pblrl_jax.core.config import Config
from pblrl_jax.core.loop import make_train
from conftest import TINY_CONFIG  # noqa: E402

TINY = TINY_CONFIG


@pytest.fixture(scope="module")
def trainer():
    return make_train(TINY)


def test_seed_groups_agree_with_one_call(trainer):
    import jax.numpy as jnp

    runs = {}
    for g in (1, 2, 4):
        out = driver.run_chunks(trainer, trainer.init(jnp.arange(4)), TINY, 6, 3, seed_groups=g)
        runs[g] = out
    for g in (2, 4):
        for k, v in runs[1].metrics.items():
            np.testing.assert_allclose(runs[g].metrics[k], v, rtol=1e-5, atol=1e-6,
                                       err_msg=f"groups={g} {k}")
        for a, b in zip(jax.tree.leaves(runs[1].state), jax.tree.leaves(runs[g].state)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
        # The discrete outcomes (episode returns of CartPole, meta-update flags) are exact.
        np.testing.assert_array_equal(runs[g].metrics["is_meta"], runs[1].metrics["is_meta"])
        np.testing.assert_array_equal(runs[g].metrics["steps"], runs[1].metrics["steps"])


def test_seed_groups_must_divide_the_seeds(trainer):
    import jax.numpy as jnp

    with pytest.raises(ValueError, match=r"seed_groups=3 is invalid: allowed auto or a divisor "
                                         r"of the 4 seeds \(1, 2, 4\)"):
        driver.run_chunks(trainer, trainer.init(jnp.arange(4)), TINY, 2, 2, seed_groups=3)
    with pytest.raises(ValueError, match="seed_groups=0"):
        driver.run_chunks(trainer, trainer.init(jnp.arange(4)), TINY, 2, 2, seed_groups=0)
    from pblrl_jax.runs import seed_groups

    assert seed_groups.default(7) in (1, 7)  # a prime: one group or one per seed
    assert 10 % seed_groups.default(10) == 0
