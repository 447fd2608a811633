"""envs/scalar_distribution.py: the check's one-line refusals, the support, and the draws
against their closed forms (scipy's distribution functions)."""

import math

import jax
import numpy as np
import pytest
from scipy import stats

from envs import scalar_distribution as sd

EXAMPLE = "a mapping like {uniform: [low, high]}"


@pytest.mark.unit
@pytest.mark.parametrize("d, key, allowed", [
    (3.0, "task.v", EXAMPLE),
    ({"uniform": [0, 1], "normal": [0, 1]}, "task.v", "exactly one of"),
    ({"uniform": [0, 1], "clip": 2}, "task.v", "exactly one of"),
    ({"normal": [0.0, -1.0]}, "task.v.normal", "a std >= 0"),
    ({"uniform": [2.0, 1.0]}, "task.v.uniform", "low <= high"),
    ({"uniform": [0.0]}, "task.v.uniform", "[low, high]"),
    ({"choice": []}, "task.v.choice", "a list of finite numbers"),
    ({"choice": [1.0, float("nan")]}, "task.v.choice", "a list of finite numbers"),
    ({"uniform": [0, 1], "min": True}, "task.v.min", "a finite number"),
    ({"normal": [0, 1], "min": 1.0, "max": 0.5}, "task.v.max", "a number >= min=1.0"),
])
def test_check_refuses_in_one_line_naming_the_key(d, key, allowed):
    with pytest.raises(ValueError) as e:
        sd.check("fam", "task.v", d, EXAMPLE)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"env 'fam': {key}=") and allowed in msg


@pytest.mark.unit
def test_check_normalises_to_floats():
    assert sd.check("f", "t", {"choice": [1, 2], "max": 3}, EXAMPLE) == {"choice": [1.0, 2.0],
                                                                        "max": 3.0}


@pytest.mark.unit
@pytest.mark.parametrize("d, lo, hi", [
    ({"uniform": [-1.0, 2.0]}, -1.0, 2.0),
    ({"uniform": [-1.0, 2.0], "max": 1.5}, -1.0, 1.5),
    ({"uniform": [-1.0, 2.0], "max": 5.0}, -1.0, 2.0),   # a clip outside the draw changes nothing
    ({"choice": [3.0, -2.0, 1.0]}, -2.0, 3.0),
    ({"normal": [0.0, 1.0]}, -math.inf, math.inf),
    ({"normal": [0.0, 1.0], "min": -0.5}, -0.5, math.inf),
])
def test_support(d, lo, hi):
    assert sd.support(d) == (lo, hi)


@pytest.mark.unit
def test_draws_follow_their_distributions():
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    def sample(d):
        return np.asarray(jax.vmap(lambda k: sd.draw(k, d))(keys), np.float64)

    u = sample({"uniform": [0.5, 1.5]})
    assert stats.kstest(u, stats.uniform(0.5, 1.0).cdf).pvalue > 1e-3
    n = sample({"normal": [10.0, 2.0]})
    assert stats.kstest(n, stats.norm(10.0, 2.0).cdf).pvalue > 1e-3
    c = sample({"choice": [-1.0, 1.0]})
    assert set(np.unique(c)) == {-1.0, 1.0}
    assert stats.binomtest(int((c > 0).sum()), len(c), 0.5).pvalue > 1e-3
    clipped = sample({"normal": [0.0, 1.0], "min": -0.5, "max": 0.5})
    assert clipped.min() == -0.5 and clipped.max() == 0.5
    # The clip puts the tails' mass on the ends: P(X <= -0.5) = Phi(-0.5).
    assert stats.binomtest(int((clipped == -0.5).sum()), len(c),
                           stats.norm.cdf(-0.5)).pvalue > 1e-3
