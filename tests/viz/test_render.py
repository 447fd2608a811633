"""`pblrl render`: a playable GIF per family (checked with imageio: frame count, size), the
episode it shows is the policy's, and bad inputs are refused in one line (exit 2)."""

import imageio.v3 as iio
import jax
import numpy as np
import pytest
import yaml

import envs
from pblrl_jax.viz import frames, render
from pblrl_jax import cli
from pblrl_jax.core.policy import make_policy
from conftest import TINY  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")

TINY = dict(TINY, tasks=4)
SHAPE = (frames.HEIGHT, frames.WIDTH, 3)


@pytest.fixture(scope="module")
def run_dir(env, tmp_path_factory):
    cfg = tmp_path_factory.mktemp("cfg") / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    out = str(tmp_path_factory.mktemp("runs") / "tiny")
    assert cli.main(["run", str(cfg), "--out", out, "--quiet", "--no-plot"]) == 0
    return out


def test_render_writes_a_gif_of_the_episode(run_dir, tmp_path, capsys):
    out = str(tmp_path / "cp.gif")
    assert cli.main(["render", run_dir, "--seed", "1", "--task", "3", "--theta", "sample",
                     "--horizon", "8", "--frames", "5", "--json", "--out", out]) == 0
    r = yaml.safe_load(capsys.readouterr().out)
    video = iio.imread(out)
    assert video.shape == (r["frames"],) + SHAPE and r["frames"] == min(5, r["episode_steps"] + 1)
    assert r["episode_steps"] <= 8 and r["task"] == 3 and r["seed"] == 1
    assert "cart, pole and goal" in r["drawn_with"]
    # Every step, by default: 1 + steps frames.
    out2 = str(tmp_path / "all.gif")
    assert cli.main(["render", run_dir, "--horizon", "6", "--out", out2]) == 0
    assert "frames 480x320" in capsys.readouterr().out
    assert iio.imread(out2).shape[1:] == SHAPE


def test_task_t_is_the_runs_task_t(run_dir):
    """--task T re-creates the task the run drew at index T (its recorded task_param)."""
    from pblrl_jax.runs import metrics_store
    from pblrl_jax.commands import render as cmd

    metrics, _ = metrics_store.load_metrics(run_dir)
    r = cmd.render_dir(run_dir, run_dir + "/../t2.gif", seed=1, task=2, horizon=2)
    assert r["task_param"] == pytest.approx(float(metrics["task_param"][1, 2]), rel=1e-6)


@pytest.mark.parametrize("args, says", [
    (["--seed", "2"], "--seed=2 is invalid: the run has seeds 0..1"),
    (["--task", "-1"], "--task='-1' is invalid"),
    (["--out", "x.png"], "allowed a file ending in .gif or .mp4"),
    (["--frames", "0"], "--frames=0 is invalid"),
])
def test_bad_inputs_are_one_line_errors(run_dir, tmp_path, capsys, args, says):
    argv = ["render", run_dir, "--out", str(tmp_path / "v.gif")] + args
    if "--out" in args:
        argv = ["render", run_dir] + args
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and says in err


def test_not_a_run_dir_and_mp4_without_writer(tmp_path, capsys):
    assert cli.main(["render", str(tmp_path), "--out", str(tmp_path / "v.gif")]) == 2
    assert "is not a pblrl run directory" in capsys.readouterr().err
    if render.mp4_writer() is None:
        with pytest.raises(Exception, match="needs an ffmpeg writer.*write a .gif instead"):
            render.check_out(str(tmp_path / "v.mp4"))


FAMILIES = [
    ("lunarlander-goal", {}, "terrain, helipad, goal flag and lander"),
    ("swimmer-vel", {}, "v_goal"),
    ("gymnax/Pendulum-v1", {}, "line plot of the observation"),
    ("gymnax/Breakout-MinAtar", {"reward_range": [0.0, 1.0]}, "heat map"),
]


@pytest.mark.parametrize("name, kw, how", FAMILIES, ids=[f[0] for f in FAMILIES])
def test_each_family_renders_a_gif(name, kw, how, tmp_path):
    fam = envs.make(name, max_steps=4, **kw)
    policy = make_policy(fam.obs_dim, fam.action_kind, fam.action_dim)
    theta = policy.init_theta(jax.random.PRNGKey(0))
    params = fam.sample_params(jax.random.PRNGKey(1))
    ep = render.episode(jax.random.PRNGKey(2), theta, fam, params, policy, 4, name)
    drawn = frames.draw(ep)
    assert how in drawn.how and drawn.frames.shape == (ep.n,) + SHAPE
    out = str(tmp_path / "v.gif")
    render.write_video(out, drawn.frames, drawn.fps)
    video = iio.imread(out)
    assert video.shape == (ep.n,) + SHAPE and 2 <= ep.n <= 5
    assert len(np.unique(video.reshape(-1, 3), axis=0)) > 2  # a picture, not a blank
    if name == "swimmer-vel":  # the fallback without OpenGL draws the same episode
        flat = frames._swimmer_projection(ep, np.zeros(ep.n))
        assert flat.shape == (ep.n,) + SHAPE


def test_episode_is_the_policys_and_stops_at_termination():
    """The returns shown are the episode's rewards, cut at the first termination."""
    fam = envs.make("cartpole-goal", max_steps=200)
    policy = make_policy(fam.obs_dim, fam.action_kind, fam.action_dim)
    theta = policy.init_theta(jax.random.PRNGKey(0))
    params = fam.sample_params(jax.random.PRNGKey(1))
    states, obs, rewards, alive = render.play(jax.random.PRNGKey(2), theta, fam.env, params,
                                              policy, 200)
    ep = render.episode(jax.random.PRNGKey(2), theta, fam, params, policy, 200, "t")
    n = int(np.sum(alive))
    assert ep.n == n + 1 and n < 200  # a random policy drops the pole
    np.testing.assert_allclose(ep.returns[-1], np.sum(rewards), rtol=1e-6)
    assert bool(fam.env.is_terminated(jax.tree.map(lambda x: x[n], states), params))
    assert not bool(fam.env.is_terminated(jax.tree.map(lambda x: x[n - 1], states), params))
    np.testing.assert_array_equal(render.pick_frames(10, 4), [0, 3, 6, 9])


def test_policy_theta_of_each_method():
    """P's mean or a draw (pblrl, single_task); MAML's phi, mean only; nothing else."""
    import types

    from pblrl_jax.commands.render import policy_theta
    from pblrl_jax.core.distributions import DiagGaussian
    from pblrl_jax.runs.errors import ConfigError

    mu = np.arange(3, dtype=np.float32)
    dist = types.SimpleNamespace(dist=DiagGaussian(mu=mu, log_var=np.full(3, -40.0, np.float32)))
    key = jax.random.PRNGKey(0)
    np.testing.assert_array_equal(policy_theta(dist, "mean", key, "pblrl"), mu)
    np.testing.assert_allclose(policy_theta(dist, "sample", key, "pblrl"), mu, atol=1e-6)
    maml = types.SimpleNamespace(phi=mu)
    np.testing.assert_array_equal(policy_theta(maml, "mean", key, "maml"), mu)
    with pytest.raises(ConfigError, match="learns a point"):
        policy_theta(maml, "sample", key, "maml")
    with pytest.raises(ConfigError, match="no policy distribution"):
        policy_theta(types.SimpleNamespace(), "mean", key, "reptile")


CLI_FAMILIES = [
    # LunarLander's loop compile is the dearest (~45 s): its renderer is checked by
    # test_each_family_renders_a_gif in CI, this path with -m slow.
    pytest.param("lunarlander-goal", {}, marks=pytest.mark.slow, id="lunarlander-goal"),
    # the C backend: the loop's cheapest compile
    pytest.param("swimmer-vel", {"backend": "mujoco"}, id="swimmer-vel"),
    pytest.param("gymnax/Pendulum-v1", {"task": {"g": {"uniform": [9.0, 11.0]}}},
                 id="gymnax/Pendulum-v1"),
]


@pytest.mark.parametrize("name, kw", CLI_FAMILIES)
def test_pblrl_render_from_a_run_of_each_family(env, name, kw, tmp_path, capsys):
    cfg = dict(TINY, env=name, env_kwargs=kw, N=1, seeds=1, tasks=2, horizon=5,
               episodes={"cost": 1, "finetune": 1, "per_update": 1})
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(cfg))
    run = str(tmp_path / "run")
    assert cli.main(["run", str(tmp_path / "c.yaml"), "--out", run, "--quiet", "--no-plot"]) == 0
    out = str(tmp_path / "v.gif")
    assert cli.main(["render", run, "--task", "1", "--frames", "3", "--json", "--out", out]) == 0
    r = yaml.safe_load(capsys.readouterr().out)
    video = iio.imread(out)
    assert video.shape == (r["frames"],) + SHAPE and r["frames"] == min(3, r["episode_steps"] + 1)
