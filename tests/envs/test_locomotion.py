"""The locomotion families (envs/locomotion.py) and `brax/<name>` families (envs/brax_family.py)
against gymnasium's HalfCheetah-v5 and Ant-v5: the models field for field, the dynamics step by
step from the same states, the rewards of sampled tasks from gymnasium's own quantities, and
the registry and config entries with their one-line errors.

The dynamics are compared in lockstep: before every step both sides start from the same state
(gymnasium's, rounded to float32, warm start zeroed), since contacts make free-running
trajectories diverge from float32 rounding within ~40 steps (the free-run check is 10 steps).
MJX compiles slowly on CPU (~35 s for HalfCheetah's step, ~50 s for Ant's), so the MJX cases
are a few steps and Ant's is marked slow.
"""

import functools
import math

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import brax_family, brax_models, locomotion_task, swimmer
from envs.mujoco_env import EnvState

GYM = {"halfcheetah-vel": "HalfCheetah-v5", "halfcheetah-dir": "HalfCheetah-v5",
       "ant-dir": "Ant-v5", "ant-goal": "Ant-v5"}
FAMILIES = tuple(GYM)


@functools.lru_cache(maxsize=None)
def _family(name, backend="mujoco"):
    return envs.make(name, max_steps=200, backend=backend)


@functools.lru_cache(maxsize=None)
def _jit_step(name, backend="mujoco"):
    return jax.jit(_family(name, backend).env.step_env)


def _gym(name, seed=0):
    kw = ({"include_cfrc_ext_in_observation": False, "terminate_when_unhealthy": False}
          if GYM[name] == "Ant-v5" else {})
    g = gym.make(GYM[name], **kw).unwrapped
    g.reset(seed=seed)
    return g


def _want_reward(name, info, xpos_after, action, p):
    """The family's reward from gymnasium's quantities (its info, its data.xpos) and task p."""
    a = np.asarray(action, np.float64)
    if name == "halfcheetah-vel":
        return -abs(info["x_velocity"] - float(p.velocity)) - 0.05 * np.sum(a ** 2)
    if name == "halfcheetah-dir":
        return float(p.direction[0]) * info["x_velocity"] - 0.05 * np.sum(a ** 2)
    if name == "ant-dir":  # Ant-v5's reward with the task's direction in place of +x
        d = np.asarray(p.direction, np.float64)
        return (d[0] * info["x_velocity"] + d[1] * info["y_velocity"] + info["reward_ctrl"]
                + info["reward_contact"] + info["reward_survive"])
    goal = np.asarray(p.goal, np.float64)
    return (-np.abs(xpos_after[:2] - goal).sum() - 0.1 * np.sum(a ** 2)
            + info["reward_contact"])


def _lockstep(name, backend, n_steps, tol):
    fam = _family(name, backend)
    env, step = fam.env, _jit_step(name, backend)
    g = _gym(name)
    params = jax.vmap(fam.sample_params)(jax.random.split(jax.random.PRNGKey(7), n_steps))
    actions = np.random.default_rng(1).uniform(-1, 1, (n_steps, env.num_actions))
    actions = actions.astype(np.float32)
    healthy_seen = {True: 0, False: 0}
    for t in range(n_steps):
        q, v = g.data.qpos.astype(np.float32), g.data.qvel.astype(np.float32)
        g.set_state(q.astype(np.float64), v.astype(np.float64))  # mj_forward: xpos of q
        g.data.qacc_warmstart[:] = 0.0
        before = (g.data.xpos[1][:2] if env.reward.position == "xpos"
                  else np.array([g.data.qpos[0], 0.0]))
        state = EnvState(qpos=jnp.asarray(q), qvel=jnp.asarray(v),
                         position=jnp.asarray(before, jnp.float32), time=0)
        np.testing.assert_array_equal(np.asarray(env.root_position(state.qpos)),
                                      before.astype(np.float32))
        p = jax.tree.map(lambda x: x[t], params)
        obs, _, rew, term, info = step(jax.random.PRNGKey(0), state, jnp.asarray(actions[t]),
                                       p)
        _, _, _, _, g_info = g.step(actions[t].astype(np.float64))
        want_obs = np.concatenate([g.data.qpos[env.exclude:], g.data.qvel])
        msg = f"{name} {backend} step {t}"
        np.testing.assert_allclose(np.asarray(obs), want_obs, atol=tol, rtol=0, err_msg=msg)
        np.testing.assert_allclose(float(info["x_velocity"]), g_info["x_velocity"], atol=tol,
                                   err_msg=msg)
        if "y_velocity" in g_info:
            np.testing.assert_allclose(float(info["y_velocity"]), g_info["y_velocity"],
                                       atol=tol, err_msg=msg)
        want = _want_reward(name, g_info, g.data.xpos[1], actions[t], p)
        np.testing.assert_allclose(float(rew), want, atol=2 * tol, err_msg=msg)
        if name == "ant-dir":
            healthy = bool(g_info["reward_survive"] > 0)
            assert bool(term) == (not healthy), msg
            healthy_seen[healthy] += 1
        if t % 25 == 24:
            g.reset(seed=t)
    return healthy_seen


@pytest.mark.parametrize("name", FAMILIES)
def test_c_backend_matches_gymnasium_step_by_step(name):
    """100 steps of U(-1, 1) actions, a new task each step: observations, velocities and the
    task's reward from gymnasium's quantities agree within float32 rounding of the state."""
    seen = _lockstep(name, "mujoco", 100, 1e-5)
    if name == "ant-dir":
        assert seen[True] > 50  # mostly healthy; termination is compared where it happens


def test_mjx_backend_matches_gymnasium_halfcheetah():
    _lockstep("halfcheetah-vel", "mjx", 5, 1e-4)


@pytest.mark.slow
def test_mjx_backend_equals_c_backend_on_ant_contacts():
    """Ant-Dir's MJX step against its C step from states with feet on the floor: qpos, qvel,
    the torso's xpos and the contact cost (`mjx.rne_postconstraint` against
    `mj_rnePostConstraint`). With elliptic friction cones on both: under gymnasium's pyramidal
    cones MJX picks other tangent axes for a contact than MuJoCo C (e.g. (0, 1, 0) against a
    capsule-aligned one), and a pyramid's friction depends on them (docs/LOCOMOTION.md)."""
    import mujoco

    from envs.mujoco_env import MuJoCoTaskEnv
    from test_mujoco_stepper import _ant_states

    model = brax_models.gymnasium_physics("ant").model
    model.opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    reward = _family("ant-dir").env.reward
    c_env, m_env = (MuJoCoTaskEnv(model, 5, reward, backend=b, exclude=2)
                    for b in ("mujoco", "mjx"))
    q, v, a = _ant_states(8, seed=3)
    p = _family("ant-dir").sample_params(jax.random.PRNGKey(0))
    steps = [jax.jit(e.step_env) for e in (c_env, m_env)]
    contact = []
    for i in range(8):
        s = EnvState(qpos=jnp.asarray(q[i]), qvel=jnp.asarray(v[i]),
                     position=jnp.asarray(q[i][:2]), time=0)
        (o1, s1, r1, t1, _), (o2, s2, r2, t2, _) = (f(jax.random.PRNGKey(0), s, a[i], p)
                                                    for f in steps)
        np.testing.assert_allclose(np.asarray(o2), np.asarray(o1), atol=2e-3, rtol=1e-3)
        np.testing.assert_allclose(np.asarray(s2.position), np.asarray(s1.position), atol=1e-4)
        np.testing.assert_allclose(float(r2), float(r1), atol=2e-3)
        assert bool(t1) == bool(t2)
        d = mujoco.MjData(model)
        d.qpos[:], d.qvel[:], d.ctrl[:] = q[i], v[i], a[i]
        mujoco.mj_step(model, d, 5)
        contact.append(d.ncon > 0)
    assert sum(contact) >= 2


@pytest.mark.parametrize("name", ["halfcheetah-vel", "ant-goal"])
def test_state_carried_across_steps_matches_gymnasium(name):
    """10 free-running steps from gymnasium's reset state: the env's own state (position
    included) carries the trajectory."""
    fam = _family(name)
    env, step = fam.env, _jit_step(name)
    g = _gym(name)
    q = jnp.asarray(g.data.qpos, jnp.float32)
    state = EnvState(qpos=q, qvel=jnp.asarray(g.data.qvel, jnp.float32),
                     position=env.root_position(q), time=0)
    p = fam.sample_params(jax.random.PRNGKey(3))
    actions = np.random.default_rng(2).uniform(-1, 1, (10, env.num_actions)).astype(np.float32)
    for t in range(10):
        obs, state, rew, _, _ = step(jax.random.PRNGKey(0), state, jnp.asarray(actions[t]), p)
        _, _, _, _, info = g.step(actions[t].astype(np.float64))
        want = np.concatenate([g.data.qpos[env.exclude:], g.data.qvel])
        np.testing.assert_allclose(np.asarray(obs), want, atol=1e-4, rtol=0, err_msg=f"{t}")
        np.testing.assert_allclose(float(rew), _want_reward(name, info, g.data.xpos[1],
                                                            actions[t], p), atol=1e-4)
    assert int(state.time) == 10


@pytest.mark.parametrize("env_name", ["halfcheetah", "ant"])
def test_models_equal_gymnasiums(env_name):
    """brax's model file with the v5 edits is gymnasium's model, every numeric field (names,
    colours and brax's <custom> numerics aside); dt 0.05, actions in [-1, 1]."""
    phys = brax_models.gymnasium_physics(env_name)
    ours = swimmer.model_arrays(phys.model)
    theirs = swimmer.model_arrays(gym.make(brax_models.GYMNASIUM[env_name]).unwrapped.model)
    cosmetic = {"geom_rgba", "numeric_adr", "numeric_data", "numeric_size"}
    assert set(ours) - cosmetic == set(theirs) - cosmetic
    diff = [k for k in set(ours) - cosmetic
            if ours[k].shape != theirs[k].shape or not np.array_equal(ours[k], theirs[k])]
    assert diff == []
    assert phys.frame_skip * phys.model.opt.timestep == pytest.approx(0.05)
    np.testing.assert_array_equal(phys.model.actuator_ctrlrange,
                                  np.tile([-1.0, 1.0], (phys.model.nu, 1)))


@pytest.mark.parametrize("env_name", ["halfcheetah", "ant"])
def test_brax_physics_is_braxs(env_name):
    """`physics: brax` steps brax's own model and the solver options brax sets for MJX."""
    import brax.envs

    ref = brax.envs.get_environment(env_name, backend="mjx")
    phys = brax_models.brax_physics(env_name)
    assert phys.frame_skip == ref._n_frames and phys.source == "brax"
    for field in ("timestep", "iterations", "ls_iterations", "integrator", "solver",
                  "disableflags"):
        assert getattr(phys.model.opt, field) == pytest.approx(
            float(getattr(ref.sys.opt, field))), field
    np.testing.assert_array_equal(phys.model.geom_contype, ref.sys.mj_model.geom_contype)
    assert phys.model.nq == ref.sys.q_size() and phys.model.nu == ref.action_size


def test_observation_layout_and_reset():
    for name, obs_dim in (("halfcheetah-vel", 17), ("halfcheetah-dir", 17), ("ant-dir", 27),
                          ("ant-goal", 29)):
        fam = _family(name)
        assert (fam.obs_dim, fam.action_kind) == (obs_dim, "continuous"), name
        assert fam.action_dim == (6 if name.startswith("half") else 8)
        assert fam.env.observation_space(fam.default_params).shape == (obs_dim,)
        space = fam.env.action_space(fam.default_params)
        np.testing.assert_array_equal(np.asarray(space.low), -np.ones(fam.action_dim))
        np.testing.assert_array_equal(np.asarray(space.high), np.ones(fam.action_dim))
    assert envs.make("ant-goal", observe_xy=False).obs_dim == 27
    fam = _family("ant-dir")
    p = fam.sample_params(jax.random.PRNGKey(0))
    obs, state = jax.vmap(fam.env.reset_env, in_axes=(0, None))(
        jax.random.split(jax.random.PRNGKey(1), 2000), p)
    m = fam.env.mj_model
    dq = np.asarray(state.qpos) - m.qpos0
    assert np.abs(dq).max() <= 0.1 and np.abs(dq).max() > 0.099  # U(-0.1, 0.1)
    assert np.asarray(state.qvel).std() == pytest.approx(0.1, rel=0.02)  # 0.1 N(0, 1)
    np.testing.assert_array_equal(np.asarray(obs),
                                  np.concatenate([state.qpos[:, 2:], state.qvel], 1))
    np.testing.assert_array_equal(np.asarray(state.position), np.asarray(state.qpos[:, :2]))


@pytest.mark.parametrize("name", FAMILIES)
def test_task_is_not_observed(name):
    """Two tasks, the same keys and actions: equal observations and states, other rewards."""
    fam = _family(name)
    p1, p2 = (fam.sample_params(jax.random.PRNGKey(k)) for k in (0, 1))
    if name == "halfcheetah-dir":
        p1, p2 = p1.replace(direction=jnp.array([1.0, 0.0])), p1.replace(
            direction=jnp.array([-1.0, 0.0]))
    o1, s1 = fam.env.reset_env(jax.random.PRNGKey(5), p1)
    o2, s2 = fam.env.reset_env(jax.random.PRNGKey(5), p2)
    np.testing.assert_array_equal(np.asarray(o1), np.asarray(o2))
    a = jnp.full((fam.action_dim,), 0.5)
    step = _jit_step(name)
    out1, out2 = step(jax.random.PRNGKey(0), s1, a, p1), step(jax.random.PRNGKey(0), s2, a, p2)
    np.testing.assert_array_equal(np.asarray(out1[0]), np.asarray(out2[0]))
    assert float(out1[2]) != float(out2[2])


def test_task_distributions():
    keys = jax.random.split(jax.random.PRNGKey(0), 20000)
    v = np.asarray(jax.vmap(_family("halfcheetah-vel").sample_params)(keys).velocity)
    assert v.min() >= 0.0 and v.max() <= 2.0 and v.mean() == pytest.approx(1.0, abs=0.02)
    d = np.asarray(jax.vmap(_family("halfcheetah-dir").sample_params)(keys).direction)
    assert set(np.unique(d[:, 0])) == {-1.0, 1.0} and np.all(d[:, 1] == 0)
    assert (d[:, 0] > 0).mean() == pytest.approx(0.5, abs=0.02)
    fam = _family("ant-dir")
    d = np.asarray(jax.vmap(fam.sample_params)(keys).direction)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-6)
    angles = np.asarray(jax.vmap(lambda k: fam.task_param(fam.sample_params(k)))(keys))
    hist, _ = np.histogram(np.mod(angles, 2 * np.pi), bins=8, range=(0, 2 * np.pi))
    np.testing.assert_allclose(hist / hist.sum(), 1 / 8, atol=0.01)
    fb = envs.make("ant-dir", forward_backward=True)
    d = np.asarray(jax.vmap(fb.sample_params)(keys).direction)
    np.testing.assert_allclose(np.abs(d[:, 0]), 1.0, atol=1e-6)
    assert (d[:, 0] > 0).mean() == pytest.approx(0.5, abs=0.02)
    goals = np.asarray(jax.vmap(_family("ant-goal").sample_params)(keys).goal)
    r = np.linalg.norm(goals, axis=1)
    assert r.max() <= 3.0 + 1e-5
    assert (r ** 2).mean() == pytest.approx(4.5, rel=0.03)  # uniform in the disk: E r^2 = R^2/2
    assert np.abs(goals.mean(0)).max() < 0.05


def test_registry_entries_and_bounds():
    fam = _family("halfcheetah-vel")
    assert fam.kwargs == {"v_min": 0.0, "v_max": 2.0, "backend": "mujoco",
                          "integrator": "euler"}
    # -|v - g| >= -(3 + 2), ctrl 0.05 x 6 actions: per step [-5.3, 0], exact but the speed
    assert fam.reward_range == pytest.approx((-5.3, 0.0))
    assert fam.return_bounds == pytest.approx((-5.3 * 200, 0.0))
    assert (fam.stochastic_step, fam.never_terminates) == (False, True)
    ant = _family("ant-dir")
    # +-3 m/s along the direction, ctrl 0.5 x 8, contact 5e-4 x 14 bodies x 6, survive 1
    assert ant.reward_range == pytest.approx((-3 - 4 - 5e-4 * 14 * 6, 3 + 1))
    assert ant.never_terminates is False
    assert ant.kwargs == {"forward_backward": False, "terminate_when_unhealthy": True,
                          "backend": "mujoco", "integrator": "rk4"}
    goal = _family("ant-goal")
    assert goal.reward_range == pytest.approx(
        (-(3 * math.sqrt(2) + 4) - 0.1 * 8 - 5e-4 * 84, 0.0))
    assert goal.never_terminates is True
    assert envs.make("ant-dir", backend="mujoco").env is ant.env  # one env per settings
    assert envs.make("ant-dir", integrator="euler").env.mj_model.opt.integrator == 0
    for name in FAMILIES:
        assert name in envs.names()
    with pytest.raises(ValueError, match=r"^env 'halfcheetah-vel': v_max=1.0 is invalid: "
                                         r"allowed a number >= v_min=2.0$"):
        envs.make("halfcheetah-vel", v_min=2.0, v_max=1.0)
    with pytest.raises(ValueError, match=r"^env 'ant-dir': backend='gpu' is invalid: allowed "
                                         r"one of \['mjx', 'mujoco'\]$"):
        envs.make("ant-dir", backend="gpu")
    with pytest.raises(ValueError, match=r"forward_backward='yes' is invalid: allowed true"):
        envs.make("ant-dir", forward_backward="yes")
    with pytest.raises(ValueError, match=r"unknown task argument\(s\) \['goal'\]"):
        envs.make("ant-dir", goal=3)


def test_brax_family_from_a_config():
    from pblrl_jax.core.config import Config, validate

    kw = {"backend": "mujoco", "task": {"velocity": {"uniform": [0.0, 2.0]}},
          "reward": {"kind": "target_velocity", "ctrl_cost": 0.05, "max_speed": 3.0}}
    c = Config(env="brax/halfcheetah", env_kwargs=kw, horizon=200)
    validate(c)
    got = c.env_kwargs_dict
    assert got["reward"]["position"] == "xpos" and got["physics"] == "brax"
    # What the config records builds the same family again (what `pblrl resume` does).
    fam = envs.make("brax/halfcheetah", max_steps=200, **got)
    assert fam.kwargs == got and fam.env is envs.make("brax/halfcheetah", **kw).env
    assert fam.reward_range == pytest.approx((-5.3, 0.0))
    assert fam.env.mj_model.opt.iterations == 4  # brax's own solver settings
    gym_phys = envs.make("brax/halfcheetah", **{**kw, "physics": "gymnasium"})
    assert gym_phys.env.mj_model.opt.iterations == 100


@pytest.mark.parametrize("kwargs, message", [
    ({"task": {"speed": {"uniform": [0, 1]}}},
     "env 'brax/halfcheetah': task={'speed': {'uniform': [0, 1]}} is invalid: allowed a "
     "mapping with exactly one of ['velocity'] (the task parameter of reward kind "
     "'target_velocity')"),
    ({"task": {"velocity": {"uniform": [2, 1]}}},
     "env 'brax/halfcheetah': task.velocity.uniform=[2, 1] is invalid: allowed low <= high"),
    ({"task": {"velocity": {"normal": [1, 0.5]}}},
     "env 'brax/halfcheetah': task.velocity={'normal': [1.0, 0.5]} is invalid: allowed a "
     "bounded draw to derive the reward range from (give min and max, or declare "
     "reward_range)"),
    ({"reward": {"kind": "speed"}},
     "env 'brax/halfcheetah': reward.kind='speed' is invalid: allowed one of "
     "['target_velocity', 'direction', 'goal']"),
    ({"reward": {"kind": "target_velocity", "ctrl": 0.1}},
     "env 'brax/halfcheetah': reward.ctrl=0.1 is invalid: allowed one of the keys"),
    ({"reward": {"kind": "target_velocity", "ctrl_cost": -1}},
     "env 'brax/halfcheetah': reward.ctrl_cost=-1 is invalid: allowed a finite number >= 0"),
    ({"reward": {"kind": "target_velocity"}},
     "env 'brax/halfcheetah': reward.max_speed=None is invalid: allowed a number > 0"),
    ({"reward": {"kind": "target_velocity", "max_speed": 3, "terminate_when_unhealthy": True}},
     "env 'brax/halfcheetah': reward.terminate_when_unhealthy=True is invalid: allowed only "
     "with reward.healthy_z (the range that defines healthy)"),
    ({"backend": "gpu"},
     "env 'brax/halfcheetah': backend='gpu' is invalid: allowed one of ['mjx', 'mujoco']"),
    ({"physics": "bullet"},
     "env 'brax/halfcheetah': physics='bullet' is invalid: allowed one of ['brax', "
     "'gymnasium']"),
    ({"reward_range": [0, -1]},
     "env 'brax/halfcheetah': reward_range=[0, -1] is invalid: allowed [low, high], finite, "
     "low < high"),
])
def test_brax_family_errors_are_one_line(kwargs, message):
    base = {"task": {"velocity": {"uniform": [0.0, 2.0]}},
            "reward": {"kind": "target_velocity", "max_speed": 3.0}, "backend": "mujoco"}
    with pytest.raises(ValueError) as e:
        envs.make("brax/halfcheetah", **{**base, **kwargs})
    assert message in str(e.value) and "\n" not in str(e.value)


def test_brax_family_unknown_name_and_config_error():
    from pblrl_jax.core.config import Config, validate

    with pytest.raises(ValueError, match=r"^env='brax/hopper' is invalid: allowed brax/<name> "
                                         r"with name one of \['ant', 'halfcheetah'\]"):
        envs.make("brax/hopper", task={}, reward={})
    with pytest.raises(ValueError, match=r"^config env_kwargs: env 'brax/ant': task.goal.disk=-1 "
                                         r"is invalid: allowed a finite number >= 0$"):
        validate(Config(env="brax/ant", env_kwargs={
            "task": {"goal": {"disk": -1}}, "reward": {"kind": "goal", "max_distance": 5}}))


def test_reward_declaration_round_trips():
    r = locomotion_task.check_reward("x", {"kind": "goal", "max_distance": 5, "norm": "l1"})
    assert locomotion_task.check_reward("x", r.to_dict()) == r
    assert brax_family.brax_family.__defaults__[0] == 200  # the literature's horizon


def test_rollout_plain_scan_equals_masked_and_terminating_ant():
    """`pblrl_jax`'s rollout: HalfCheetah (never terminates) as one plain scan, bit-identical
    to the masked while_loop; Ant-Dir's masked episodes end where the ant is unhealthy."""
    from pblrl_jax.core.policy import make_policy
    from pblrl_jax.core.rollout import rollout

    horizon = 30
    fam = envs.make("halfcheetah-vel", max_steps=horizon, backend="mujoco")
    pol = make_policy(17, "continuous", 6)
    theta = pol.init_theta(jax.random.PRNGKey(0))
    params = fam.sample_params(jax.random.PRNGKey(1))
    trajs = [jax.jit(lambda k, nt=nt: rollout(k, theta, fam.env, params, pol, 3, horizon,
                                              stochastic_step=False, never_terminates=nt))(
        jax.random.PRNGKey(2)) for nt in (True, False)]
    for a, b in zip(jax.tree.leaves(trajs[0]), jax.tree.leaves(trajs[1])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    lo, hi = fam.return_bounds
    assert bool(jnp.all((trajs[0].returns > lo) & (trajs[0].returns <= hi)))
    ant = envs.make("ant-dir", max_steps=horizon, backend="mujoco", integrator="euler")
    pol = make_policy(27, "continuous", 8)
    theta = 3.0 * pol.init_theta(jax.random.PRNGKey(0))  # large weights: the ant tumbles
    traj = jax.jit(lambda k: rollout(k, theta, ant.env, ant.sample_params(k), pol, 4, horizon,
                                     stochastic_step=False, never_terminates=False))(
        jax.random.PRNGKey(3))
    assert traj.rewards.shape == (horizon, 4)
    assert bool(jnp.all(jnp.isfinite(traj.rewards)))


def test_gymnax_api_with_auto_reset_on_termination():
    """gymnax's wrappers over Ant-Dir (C backend): an unhealthy step resets the episode."""
    from gymnax.wrappers import FlattenObservationWrapper, LogWrapper

    fam = _family("ant-dir")
    env = LogWrapper(FlattenObservationWrapper(fam.env))
    params = fam.sample_params(jax.random.PRNGKey(0))
    _, state = env.reset(jax.random.PRNGKey(1), params)
    # Lift the torso above healthy_z's 1.0: the next step terminates and auto-resets.
    inner = state.env_state.replace(qpos=state.env_state.qpos.at[2].set(1.5))
    state = state.replace(env_state=inner)
    step = jax.jit(env.step)
    obs, state2, reward, term, trunc, info = step(jax.random.PRNGKey(2), state,
                                                  jnp.zeros(8), params)
    assert bool(term) and not bool(trunc) and obs.shape == (27,)
    assert float(state2.env_state.qpos[2]) < 1.0  # reset
    assert int(state2.env_state.time) == 0


@pytest.mark.slow
def test_brax_family_steps_as_braxs_own_env():
    """`brax/halfcheetah` (MJX, brax's physics, position "xpos") against brax's own env: the
    same observations and brax's `x_velocity` metric over 3 steps from brax's reset, within
    float32 rounding."""
    import warnings

    import brax.envs

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = brax.envs.get_environment("halfcheetah", backend="mjx")
    fam = envs.make("brax/halfcheetah", backend="mjx", task={"velocity": {"uniform": [0, 2]}},
                    reward={"kind": "target_velocity", "max_speed": 3.0})
    bstate = jax.jit(ref.reset)(jax.random.PRNGKey(0))
    ps = bstate.pipeline_state
    state = EnvState(qpos=ps.q, qvel=ps.qd, position=ps.x.pos[0, :2], time=0)
    np.testing.assert_allclose(np.asarray(fam.env.get_obs(state)), np.asarray(bstate.obs),
                               atol=1e-6)
    bstep, step = jax.jit(ref.step), jax.jit(fam.env.step_env)
    p = fam.sample_params(jax.random.PRNGKey(1))
    for t in range(3):
        a = jax.random.uniform(jax.random.PRNGKey(10 + t), (6,), minval=-1, maxval=1)
        bstate = bstep(bstate, a)
        obs, state, _, _, info = step(jax.random.PRNGKey(0), state, a, p)
        # float32 on both sides, other op orders: ~3e-5 on velocities of ~3 after 3 steps
        np.testing.assert_allclose(np.asarray(obs), np.asarray(bstate.obs), atol=1e-4,
                                   rtol=1e-5)
        np.testing.assert_allclose(float(info["x_velocity"]),
                                   float(bstate.metrics["x_velocity"]), atol=1e-4)
