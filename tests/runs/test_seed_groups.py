"""Seed groups' one rule: parse, the auto rule, resolve (a G that does not divide the seeds is
refused with one line), and split/join/Pool giving back the tree they cut."""

import jax.numpy as jnp
import numpy as np
import pytest

from pblrl_jax.runs import devices, seed_groups

pytestmark = pytest.mark.unit


@pytest.mark.parametrize("text, value", [("auto", "auto"), (" AUTO ", "auto"), ("3", 3), (3, 3),
                                         ("0", None), (0, None), (True, None), ("x", None),
                                         (2.0, None), ("-1", None)])
def test_parse(text, value):
    assert seed_groups.parse(text) == value


def test_auto_is_one_group_per_core_of_about_five_seeds(monkeypatch):
    monkeypatch.setattr(devices, "cores", lambda: 2)
    assert [seed_groups.default(s) for s in (1, 2, 3, 4, 10, 12, 100, 7)] == \
        [1, 2, 3, 2, 2, 3, 20, 7]
    monkeypatch.setattr(devices, "cores", lambda: 4)
    assert seed_groups.default(12) == 4 and seed_groups.default(10) == 5


def test_resolve_one_meaning(monkeypatch):
    monkeypatch.setattr(devices, "cores", lambda: 2)
    assert seed_groups.resolve("auto", 10) == 2 and seed_groups.resolve(5, 10) == 5
    with pytest.raises(ValueError, match=r"^--seed-groups=3 is invalid: allowed auto or a "
                                         r"divisor of the 10 seeds \(1, 2, 5, 10\)$"):
        seed_groups.resolve(3, 10, "--seed-groups")
    with pytest.raises(ValueError, match="seed_groups='two' is invalid: allowed an integer"):
        seed_groups.resolve("two", 10)


def test_split_join_and_pool_give_back_the_tree():
    tree = {"a": jnp.arange(12.0).reshape(6, 2), "b": jnp.arange(6)}
    parts = seed_groups.split(tree, 3)
    assert [p["b"].tolist() for p in parts] == [[0, 1], [2, 3], [4, 5]]
    # cut on the host: numpy views, no slice program compiled per leaf and part
    assert all(isinstance(x, np.ndarray) for p in parts for x in p.values())
    with seed_groups.Pool(3) as pool:
        doubled = pool.map(lambda p: {k: v * 2 for k, v in p.items()}, parts)
    back = seed_groups.join(doubled, jnp.concatenate)
    np.testing.assert_array_equal(back["a"], tree["a"] * 2)
    assert seed_groups.split(tree, 1) == [tree] and seed_groups.join([tree], None) is tree
    grid = jnp.zeros((2, 6, 1))  # the seed axis second, as a sweep's
    assert [p.shape for p in seed_groups.split(grid, 2, axis=1)] == [(2, 3, 1)] * 2


def test_a_subset_of_the_seeds_takes_the_largest_divisor_up_to_g(monkeypatch):
    monkeypatch.setattr(devices, "cores", lambda: 2)
    assert [seed_groups.for_subset(4, n) for n in (1, 6, 7, 8)] == [1, 3, 1, 4]
    assert seed_groups.for_subset("auto", 10) == seed_groups.default(10) == 2
