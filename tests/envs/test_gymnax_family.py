"""gymnax environments as task families from a config (envs/gymnax_family.py)."""

import dataclasses
import math

import gymnax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from pblrl_jax.core.config import Config
from pblrl_jax.runs import runformat, experiment_file as yaml_config

TASK = {"g": {"normal": [10.0, 1.0], "min": 9.0}, "m": {"uniform": [0.5, 1.5]},
        "max_torque": {"choice": [1.0, 2.0, 3.0]}}


@pytest.fixture(scope="module")
def draws():
    fam = envs.make("gymnax/Pendulum-v1", max_steps=50, task=TASK)
    params = jax.jit(jax.vmap(fam.sample_params))(jax.random.split(jax.random.PRNGKey(0), 20000))
    return fam, params


def test_declared_distributions_are_drawn(draws):
    from scipy import stats

    _, p = draws
    g, m, tq = map(np.asarray, (p.g, p.m, p.max_torque))
    # g: N(10, 1) clipped below at 9: the clipped normal's moments in closed form.
    a = (9.0 - 10.0) / 1.0
    phi, cdf = stats.norm.pdf(a), stats.norm.cdf(a)
    mean_clip = 9.0 * cdf + (10.0 * (1 - cdf) + 1.0 * phi)
    assert g.min() == pytest.approx(9.0) and (g == np.float32(9.0)).mean() == pytest.approx(cdf, abs=0.01)
    assert g.mean() == pytest.approx(mean_clip, abs=0.02)
    assert m.min() >= 0.5 and m.max() <= 1.5
    assert m.mean() == pytest.approx(1.0, abs=0.01) and m.var() == pytest.approx(1 / 12, rel=0.05)
    values, counts = np.unique(tq, return_counts=True)
    np.testing.assert_allclose(values, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(counts / counts.sum(), [1 / 3] * 3, atol=0.015)
    assert stats.kstest((m - 0.5), "uniform").pvalue > 1e-3


def test_other_fields_keep_gymnax_defaults_and_horizon_is_the_runs(draws):
    _, p = draws
    _, default = gymnax.make("Pendulum-v1")
    for f in dataclasses.fields(default):
        if f.name in TASK:
            continue
        got = np.asarray(getattr(p, f.name))
        want = 50 if f.name == "max_steps_in_episode" else getattr(default, f.name)
        np.testing.assert_array_equal(got, np.full(got.shape, want, got.dtype), err_msg=f.name)


def test_known_reward_range_bounds_every_step():
    """Pendulum's range from its reward formula, at the largest max_speed / max_torque the task
    can draw: random actions on random tasks never leave it (so nothing is clipped)."""
    fam = envs.make("gymnax/Pendulum-v1", max_steps=100, task=TASK)
    lo, hi = fam.reward_range
    assert lo == pytest.approx(-(math.pi ** 2 + 0.1 * 8.0 ** 2 + 0.001 * 3.0 ** 2)) and hi == 0.0
    assert fam.return_bounds == pytest.approx((100 * lo, 0.0))

    def episode(key):
        k_task, k_reset, k_act = jax.random.split(key, 3)
        params = fam.sample_params(k_task)
        obs, state = fam.env.reset_env(k_reset, params)

        def step(state, k):
            a = jax.random.uniform(k, (1,), minval=-5.0, maxval=5.0)
            _, state, r, _, _ = fam.env.step_env(k, state, a, params)
            return state, r

        return jax.lax.scan(step, state, jax.random.split(k_act, 100))[1]

    r = np.asarray(jax.jit(jax.vmap(episode))(jax.random.split(jax.random.PRNGKey(1), 256)))
    assert r.min() >= lo and r.max() <= hi
    assert fam.obs_dim == 3 and fam.action_kind == "continuous" and fam.action_dim == 1


def test_minatar_observations_are_flat_and_integer_fields_round():
    fam = envs.make("gymnax/SpaceInvaders-MinAtar", max_steps=20, reward_range=[0.0, 1.0],
                    task={"enemy_move_interval": {"uniform": [8, 14]}})
    assert fam.obs_dim == 10 * 10 * 6 and fam.action_kind == "discrete" and fam.action_dim == 4
    p = jax.vmap(fam.sample_params)(jax.random.split(jax.random.PRNGKey(0), 500))
    v = np.asarray(p.enemy_move_interval)
    assert v.dtype == np.int32 and set(np.unique(v)) <= set(range(8, 15)) and len(set(v)) == 7
    obs, _ = fam.env.reset_env(jax.random.PRNGKey(0), fam.sample_params(jax.random.PRNGKey(1)))
    assert obs.shape == (600,) and obs.dtype == jnp.float32
    assert fam.return_bounds == (0.0, 20.0)


@pytest.mark.parametrize("kw,needle", [
    (dict(task={"gravity": {"normal": [10, 1]}}),
     "task.gravity={'normal': [10, 1]} is invalid: allowed a field of its EnvParams: "
     "['dt', 'g', 'l', 'm', 'max_speed', 'max_torque']"),
    (dict(task={"g": {"gauss": [10, 1]}}), "exactly one of ['normal', 'uniform', 'choice']"),
    (dict(task={"g": {"uniform": [2, 1]}}), "low <= high"),
    (dict(task={"max_speed": {"normal": [8, 1]}}), "give max_speed a `max`, or declare"),
    (dict(task={"max_steps_in_episode": {"choice": [10]}}), "is the run's horizon"),
    (dict(reward_range=[0, -1]), "reward_range=[0, -1] is invalid: allowed [low, high]"),
])
def test_wrong_task_specs_name_the_real_fields(kw, needle):
    with pytest.raises(ValueError) as e:
        Config(env="gymnax/Pendulum-v1", env_kwargs=kw)
    msg = str(e.value)
    assert needle in msg and "\n" not in msg


def test_unknown_env_and_unknown_range():
    with pytest.raises(ValueError, match="gymnax/<id> with id one of"):
        Config(env="gymnax/NoSuchEnv-v0")
    with pytest.raises(ValueError, match="Breakout-MinAtar's is not known"):
        Config(env="gymnax/Breakout-MinAtar")


def test_yaml_shorthand_and_identity_round_trip(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text("env: gymnax/Pendulum-v1\ntask: {g: {normal: [10.0, 1.0], min: 5.0}}\n"
                    "horizon: 30\nseeds: 1\ntasks: 2\n")
    spec = yaml_config.load(str(path)).runs[0]
    c = spec.config
    assert c.env_kwargs_dict["task"] == {"g": {"min": 5.0, "normal": [10.0, 1.0]}}
    hash(c.static_part().values().__repr__())
    jax.tree_util.tree_structure(c).__hash__()  # static fields hashable: the jit cache needs it
    again = Config.from_dict(c.to_dict())
    assert again == c
    # The identity of a spec rebuilt from the round-tripped config, with the run settings the
    # file gave (keep and seed groups included), is the file's: before and after resolving auto.
    rebuilt = runformat.RunSpec(config=again, seeds=1, tasks=2, chunk=2, checkpoint_every=2,
                                keep=spec.keep, seed_groups=spec.seed_groups)
    assert rebuilt.identity_hash() == spec.identity_hash()
    assert rebuilt.resolved().identity_hash() == spec.resolved().identity_hash()
