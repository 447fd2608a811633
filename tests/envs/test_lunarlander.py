"""LunarLander port against gymnasium's Box2D LunarLander-v3 (committed traces, no Box2D needed).

Traces: tests/data/lunarlander_reference.npz, written by scripts/make_lunar_reference.py.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import lunarlander as ll
from envs import registry

DATA = os.path.join(os.path.dirname(__file__), "..", "data", "lunarlander_reference.npz")
ENV = ll.LunarLander()
PARAMS = ENV.default_params


@pytest.fixture(scope="module")
def ref():
    return dict(np.load(DATA))


def _replay(state, actions, disp):
    def f(st, x):
        a, d = x
        obs, st, r, term, _ = ENV.step_explicit(st, jnp.maximum(a, 0), d, PARAMS)
        return st, (obs, r, term)

    return jax.lax.scan(f, state, (actions, disp))[1]


_reset_v = jax.jit(jax.vmap(ENV.reset_explicit, in_axes=(0, 0, None)))
_replay_v = jax.jit(jax.vmap(_replay))


def _run(heights, force, actions, disp):
    obs0, st = _reset_v(jnp.asarray(heights, jnp.float32), jnp.asarray(force, jnp.float32), PARAMS)
    obs, rew, term = _replay_v(st, jnp.asarray(actions, jnp.int32), jnp.asarray(disp, jnp.float32))
    return np.concatenate([np.asarray(obs0)[:, None], np.asarray(obs)], 1), rew, term


def test_mass_properties_match_box2d():
    # Box2D: hull mass 4.81667, inertia about the origin 0.833315, local centre (0, 0.101307).
    assert ll.M_HULL == pytest.approx(4.816667, rel=1e-5)
    assert ll.C_HULL[1] == pytest.approx(0.101307, abs=1e-5)
    assert ll.I_HULL + ll.M_HULL * ll.C_HULL[1] ** 2 == pytest.approx(0.833315, rel=1e-5)
    assert ll.M_LEG == pytest.approx(0.0711111, rel=1e-5)


def test_terrain_recipe():
    h = np.random.default_rng(0).uniform(0, ll.H / 2, 12)
    t = np.asarray(ll.terrain_from_heights(h))
    hh = h.copy()
    hh[3:8] = ll.H / 4
    expect = [0.33 * (hh[i - 1] + hh[i] + hh[i + 1]) for i in range(11)]
    np.testing.assert_allclose(t, expect, rtol=1e-6)
    np.testing.assert_allclose(t[4:7], 0.99 * ll.H / 4, rtol=1e-6)  # flat helipad


def test_free_fall_matches_box2d(ref):
    n, steps = ref["ff_obs"].shape[:2]
    obs, _, term = _run(
        ref["ff_heights"], ref["ff_force"], np.zeros((n, steps - 1)), np.zeros((n, steps - 1, 2))
    )
    err = np.abs(obs - ref["ff_obs"]).max()
    assert err < 5e-3, err
    assert not np.asarray(term).any()


def test_replay_until_first_contact(ref):
    obs, _, _ = _run(ref["rp_heights"], ref["rp_force"], ref["rp_actions"], ref["rp_disp"])
    worst = 0.0
    for i, n in enumerate(ref["rp_length"]):
        # obs[0..n-2]: every step before the one on which Box2D first reports a contact (the port's
        # contacts respond one step earlier than Box2D's; see docs/LUNARLANDER.md).
        e = np.abs(obs[i, : n - 1, :6] - ref["rp_obs"][i, : n - 1, :6]).max()
        worst = max(worst, e)
    assert worst < 2e-2, worst


def _heuristic_episode(key, heights, force, horizon=600):
    obs, st = ENV.reset_explicit(heights, force, PARAMS)

    def f(c, k):
        obs, st, done, ret, n, slept = c
        obs2, st2, r, term, info = ENV.step_env(k, st, ll.heuristic(obs), PARAMS)
        alive = ~done
        st = jax.tree.map(lambda a, b: jnp.where(alive, a, b), st2, st)
        return (
            jnp.where(alive, obs2, obs), st, done | term, ret + jnp.where(alive, r, 0.0),
            n + alive, slept | (alive & info["asleep"]),
        ), None

    c0 = (obs, st, jnp.array(False), jnp.float32(0), jnp.int32(0), jnp.array(False))
    c, _ = jax.lax.scan(f, c0, jax.random.split(key, horizon))
    return c[3], c[4], c[5]


@pytest.fixture(scope="module")
def heuristic_outcomes(ref):
    n = len(ref["hs_seeds"])
    ret, length, slept = jax.jit(jax.vmap(_heuristic_episode))(
        jax.random.split(jax.random.key(0), n),
        jnp.asarray(ref["hs_heights"], jnp.float32), jnp.asarray(ref["hs_force"], jnp.float32),
    )
    return np.asarray(ret), np.asarray(length), np.asarray(slept)


def test_heuristic_lands(heuristic_outcomes, ref):
    # Dispersions from jax keys (not Box2D's draws), 600 steps: the port 88% slept, mean return
    # 224.7 with key 0 (86-92%, 225-249 over keys 0-3). Box2D itself, given other dispersion draws
    # on the same seeds, scores 82-94% and 214-246 (docs/LUNARLANDER.md).
    ret, length, slept = heuristic_outcomes
    assert slept.mean() >= 0.80
    assert abs(ret.mean() - ref["hs_ret"].mean()) <= 50


def _box2d_draws(seed, horizon):
    """gymnasium's draws for `seed` (np_random(seed) is numpy's default_rng(seed)): 12 terrain
    heights, the initial force, the reset step's two dispersions, then two per step."""
    rng = np.random.default_rng(int(seed))
    heights = rng.uniform(0, ll.H / 2, size=12)
    force = rng.uniform(-1000, 1000, size=2)
    rng.uniform(-1, 1, size=2)
    return heights, force, rng.uniform(-1, 1, size=(horizon, 2))


def _heuristic_episode_paired(heights, force, disp):
    obs, st = ENV.reset_explicit(heights, force, PARAMS)

    def f(c, d):
        obs, st, done, ret, n, slept = c
        obs2, st2, r, term, info = ENV.step_explicit(st, ll.heuristic(obs), d, PARAMS)
        alive = ~done
        st = jax.tree.map(lambda a, b: jnp.where(alive, a, b), st2, st)
        return (
            jnp.where(alive, obs2, obs), st, done | term, ret + jnp.where(alive, r, 0.0),
            n + alive, slept | (alive & info["asleep"]),
        ), None

    c0 = (obs, st, jnp.array(False), jnp.float32(0), jnp.int32(0), jnp.array(False))
    c, _ = jax.lax.scan(f, c0, disp)
    return c[3], c[4], c[5]


def test_heuristic_lands_target(ref):
    # Fully paired with the Box2D runs in the npz: same terrain, initial force and every engine
    # dispersion draw, same 1000-step horizon. Measured: the port 94% slept, mean return 250.0;
    # Box2D 98%, 264.6 (median per-seed |difference| 2.8).
    horizon = int(ref["hs_length"].max())
    draws = [_box2d_draws(s, horizon) for s in ref["hs_seeds"]]
    heights, force, disp = (np.stack(x) for x in zip(*draws))
    np.testing.assert_array_equal(heights, ref["hs_heights"])  # the pairing is real
    np.testing.assert_array_equal(force, ref["hs_force"])
    ret, length, slept = map(np.asarray, jax.jit(jax.vmap(_heuristic_episode_paired))(
        jnp.asarray(heights, jnp.float32), jnp.asarray(force, jnp.float32),
        jnp.asarray(disp, jnp.float32),
    ))
    assert slept.mean() >= 0.90, slept.mean()
    assert abs(ret.mean() - ref["hs_ret"].mean()) <= 25, ret.mean()


def test_goal_sparse_reward_formula():
    fam = registry.make("lunarlander-goal", max_steps=300)
    params = fam.sample_params(jax.random.key(3))
    assert -1.0 <= float(params.x_goal) <= 1.0
    obs, st = fam.env.reset_env(jax.random.key(1), params)

    def f(c, k):
        obs, st, done = c
        obs2, st2, r, term, info = fam.env.step_env(k, st, ll.heuristic(obs), params)
        st = jax.tree.map(lambda a, b: jnp.where(done, b, a), st2, st)
        return (jnp.where(done, obs, obs2), st, done | term), (obs2, r, term, done, info)

    _, (obs_t, r, term, was_done, info) = jax.jit(
        lambda k: jax.lax.scan(f, (obs, st, jnp.array(False)), jax.random.split(k, 600))
    )(jax.random.key(2))
    live = ~np.asarray(was_done)
    r, term = np.asarray(r)[live], np.asarray(term)[live]
    assert term[-1]
    x = float(np.asarray(obs_t)[live][-1, 0])
    out = abs(x) >= 1.0
    expect = -100.0 if out else 100.0 * np.exp(-abs(x - float(params.x_goal)))
    assert r[-1] == pytest.approx(expect, rel=1e-5)
    assert np.all(r[:-1] == 0.0)
    lo, hi = fam.return_bounds
    assert lo <= r.sum() <= hi


def test_goal_not_in_observation():
    fam = registry.make("lunarlander-goal")
    key = jax.random.key(0)
    p1, p2 = fam.sample_params(jax.random.key(1)), fam.sample_params(jax.random.key(2))
    o1, s1 = fam.env.reset_env(key, p1)
    o2, s2 = fam.env.reset_env(key, p2)
    np.testing.assert_array_equal(o1, o2)
    a1 = fam.env.step_env(key, s1, 2, p1)[0]
    a2 = fam.env.step_env(key, s2, 2, p2)[0]
    np.testing.assert_array_equal(a1, a2)


def test_jit_vmap_over_tasks():
    fam = registry.make("lunarlander-goal", reward="dense")
    params = jax.vmap(fam.sample_params)(jax.random.split(jax.random.key(0), 8))
    keys = jax.random.split(jax.random.key(1), 8)
    obs, st = jax.jit(jax.vmap(fam.env.reset_env))(keys, params)
    step = jax.jit(jax.vmap(fam.env.step_env))
    obs2, st2, r, term, _ = step(keys, st, jnp.full((8,), 2), params)
    assert obs2.shape == (8, 8) and r.shape == (8,) and term.shape == (8,)
    assert np.isfinite(np.asarray(obs2)).all()
    # dense shaping depends on the goal: same state, different goals, different rewards
    assert np.unique(np.asarray(r).round(4)).size > 1


def test_skipping_free_sweeps_changes_nothing():
    """A substep skips its contact sweeps when no point can get an impulse: bit-identical to
    running every sweep, under vmap (where the sweeps run while any lane touches), through
    landings, crashes and flight."""
    def run(env):
        def f(key):
            keys = jax.random.split(key, 8)
            obs, st = jax.vmap(env.reset_env, in_axes=(0, None))(keys, PARAMS)

            def body(c, k):
                obs, st = c
                a = jax.vmap(ll.heuristic)(obs)
                a = jnp.where(jnp.arange(8) < 2, 0, a)  # two lanes fall freely and crash
                obs, st, r, term, _ = jax.vmap(env.step_env, in_axes=(0, 0, 0, None))(
                    jax.random.split(k, 8), st, a, PARAMS)
                return (obs, st), (obs, r, term, st.contact)

            return jax.lax.scan(body, (obs, st), jax.random.split(key, 250))[1]
        return jax.jit(f)(jax.random.key(4))

    obs, rew, term, contact = run(ll.LunarLander(skip_free=True))
    obs_ref, rew_ref, term_ref, _ = run(ll.LunarLander(skip_free=False))
    np.testing.assert_array_equal(np.asarray(obs), np.asarray(obs_ref))
    np.testing.assert_array_equal(np.asarray(rew), np.asarray(rew_ref))
    np.testing.assert_array_equal(np.asarray(term), np.asarray(term_ref))
    contact = np.asarray(contact).any(-1)  # [T, 8] a leg touches
    assert contact.any(1).sum() > 20 and (~contact.any(1)).sum() > 20  # both kinds of batch step
    assert np.asarray(term)[:, :2].any(0).all()  # the free-falling lanes ended


def test_registry_kwargs():
    with pytest.raises(ValueError):
        registry.make("lunarlander-goal", reward="nope")
    with pytest.raises(ValueError):
        registry.make("lunarlander-goal", goal_low=1.0, goal_high=-1.0)
    fam = registry.make("lunarlander")
    assert fam.reward_range == ll.DENSE_STEP_RANGE and fam.final_reward_range == ll.DENSE_FINAL_RANGE
    assert fam.return_bounds == (299 * -5.0 - 100.0, 299 * 5.0 + 100.0)
