"""YAML experiment configs: loading, overrides, validation messages, the shipped experiments/."""

import os

import pytest
import yaml

from pblrl_jax.runs import runformat, experiment_file as yaml_config
from pblrl_jax.runs.errors import ConfigError
from conftest import TINY  # noqa: E402

pytestmark = pytest.mark.unit  # fast: nothing here compiles a run

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
EXPERIMENTS = os.path.join(REPO, "experiments")

TINY = {k: v for k, v in TINY.items() if k != "checkpoint_every"}


def _with(**kw):
    d = {k: (dict(v) if isinstance(v, dict) else v) for k, v in TINY.items()}
    for k, v in kw.items():
        if v is _DROP:
            d.pop(k, None)
        else:
            d[k] = v
    return d


_DROP = object()


def test_tiny_parses():
    exp = yaml_config.parse(_with(), "tiny.yaml")
    assert not exp.grouped and len(exp.runs) == 1
    r = exp.runs[0]
    assert (r.seeds, r.tasks, r.chunk, r.checkpoint_every, r.keep) == (2, 8, 2, 2, 3)
    c = r.config
    assert (c.N, c.horizon, c.cost_episodes, c.finetune_episodes) == (2, 20, 2, 2)
    # env_kwargs are resolved with the env's defaults
    assert c.env_kwargs_dict == {"s": 0.1, "mean": 0.0}


def test_resolved_round_trip(tmp_path):
    r = yaml_config.parse(_with(alpha=3e-4, description="x"), "t").runs[0]
    path = str(tmp_path / "config.yaml")
    runformat.dump_yaml(r.to_dict(), path, header="a header")
    back = yaml_config.load_run_spec(path)
    assert back.identity() == r.identity() and back.identity_hash() == r.identity_hash()
    assert back.to_dict() == r.to_dict()


def test_stored_configs_without_kernels_mean_the_reference_kernels(tmp_path):
    """A run directory written before `kernels` existed has no such key: it is read as the
    kernels it ran with ("reference"), keeps its identity hash, and is written back without the
    key; a new run's config.yaml records today's default ("closed") explicitly; an experiment
    file a user writes gets it."""
    r = yaml_config.parse(_with(kernels="reference"), "t").runs[0]
    assert "kernels" not in r.to_dict()
    path = str(tmp_path / "config.yaml")
    runformat.dump_yaml(r.to_dict(), path)
    old = yaml_config.load_run_spec(path, stored=True)
    assert old.config.kernels == "reference" and old.identity_hash() == r.identity_hash()
    assert yaml_config.load_run_spec(path).config.kernels == "closed"  # not a stored file
    new = yaml_config.parse(_with(), "t").runs[0]
    assert new.config.kernels == "closed" and new.to_dict()["kernels"] == "closed"
    runformat.dump_yaml(new.to_dict(), path)
    assert yaml_config.load_run_spec(path, stored=True).identity_hash() == new.identity_hash()
    with pytest.raises(ConfigError, match="kernels='slow' is invalid: allowed one of "
                                          r"\['closed', 'fast', 'reference'\]"):
        yaml_config.parse(_with(kernels="slow"), "t")


def test_seed_groups_default_to_auto_and_stored_files_without_them_mean_one(tmp_path,
                                                                           monkeypatch):
    from pblrl_jax.runs import devices, seed_groups

    monkeypatch.setattr(devices, "cores", lambda: 2)
    assert [seed_groups.default(s) for s in (1, 2, 3, 4, 10, 12, 100, 7)] == \
        [1, 2, 3, 2, 2, 3, 20, 7]
    r = yaml_config.parse(_with(seeds=10), "t").runs[0]
    assert r.seed_groups == "auto"  # parsing asks no hardware: resolved when the run starts
    r = r.resolved()
    assert r.seed_groups == 2 and r.to_dict()["seed_groups"] == 2
    one = yaml_config.parse(_with(seeds=10, seed_groups=1), "t").runs[0]
    path = str(tmp_path / "config.yaml")
    runformat.dump_yaml(one.to_dict(), path)
    assert "seed_groups" not in one.to_dict()
    back = yaml_config.load_run_spec(path, stored=True)
    assert back.seed_groups == 1 and back.identity_hash() == one.identity_hash()
    with pytest.raises(ConfigError, match="config seed_groups=3 is invalid: allowed auto or a "
                                          "divisor"):
        yaml_config.parse(_with(seeds=10, seed_groups=3), "t")
    with pytest.raises(ConfigError, match="config seed_groups='many' is invalid"):
        yaml_config.parse(_with(seeds=10, seed_groups="many"), "t")


def test_scientific_floats_are_floats(tmp_path):
    p = tmp_path / "e.yaml"
    p.write_text("alpha: 1e-4\nbeta: 3E-3\nN: 5\n")
    c = yaml_config.load(str(p)).runs[0].config
    assert c.alpha == 1e-4 and c.beta == 3e-3 and isinstance(c.alpha, float)


def test_overrides(tmp_path):
    p = tmp_path / "e.yaml"
    p.write_text(yaml.safe_dump(TINY))
    exp = yaml_config.load(str(p), ["N=25", "env_kwargs.s=0.5", "episodes.cost=4",
                                    "seeds=3", "description=hello world"])
    r = exp.runs[0]
    assert r.config.N == 25 and r.config.env_kwargs_dict["s"] == 0.5
    assert r.config.cost_episodes == 4 and r.seeds == 3 and r.description == "hello world"
    with pytest.raises(ConfigError, match="expected key=value"):
        yaml_config.load(str(p), ["N"])
    with pytest.raises(ConfigError, match="unknown key 'NN'"):
        yaml_config.load(str(p), ["NN=3"])


def test_method_list_and_sweep_make_a_grid():
    exp = yaml_config.parse(_with(method=["pblrl", "single_task"], sweep={"N": [2, 4]}), "t")
    assert exp.grouped
    assert [r.name for r in exp.runs] == ["pblrl/N=2", "pblrl/N=4", "single_task/N=2",
                                          "single_task/N=4"]
    assert [r.config.N for r in exp.runs] == [2, 4, 2, 4]
    exp = yaml_config.parse(_with(sweep={"env_kwargs.s": [0.1, 0.5]}), "t")
    assert [r.name for r in exp.runs] == ["env_kwargs.s=0.1", "env_kwargs.s=0.5"]
    assert exp.runs[1].config.env_kwargs_dict["s"] == 0.5
    exp = yaml_config.parse(_with(method=["pblrl"]), "t")
    assert exp.grouped and exp.runs[0].name == "pblrl"


def test_sweep_list_of_points_runs_them_as_given():
    design = [{"alpha": 0.001, "beta": 0.01}, {"beta": 0.1, "alpha": 0.003}, {"alpha": 0.01,
                                                                              "beta": 0.03}]
    exp = yaml_config.parse(_with(sweep=design), "t")
    assert exp.grouped
    # Keys in the first point's order, points in the list's order (not a grid: 3 runs, not 9).
    assert [r.name for r in exp.runs] == ["alpha=0.001,beta=0.01", "alpha=0.003,beta=0.1",
                                          "alpha=0.01,beta=0.03"]
    assert [(r.config.alpha, r.config.beta) for r in exp.runs] == [(0.001, 0.01), (0.003, 0.1),
                                                                   (0.01, 0.03)]
    exp = yaml_config.parse(_with(sweep=[{"env_kwargs.s": 0.5, "N": 4}]), "t")
    assert exp.runs[0].config.env_kwargs_dict["s"] == 0.5 and exp.runs[0].config.N == 4


def test_add_grid_crosses_points_and_extends_axes():
    pts = [{"alpha": 0.001}, {"alpha": 0.01}]
    assert yaml_config.add_grid("t", pts, {"beta": [0.1, 0.2]}) == [
        {"alpha": 0.001, "beta": 0.1}, {"alpha": 0.001, "beta": 0.2},
        {"alpha": 0.01, "beta": 0.1}, {"alpha": 0.01, "beta": 0.2}]
    assert yaml_config.add_grid("t", pts, {}) == pts
    assert yaml_config.add_grid("t", {"N": [2]}, {"beta": [0.1]}) == {"N": [2], "beta": [0.1]}
    assert yaml_config.add_grid("t", None, {"beta": [0.1]}) == {"beta": [0.1]}
    with pytest.raises(ConfigError, match="--grid 'alpha' is also in t's sweep points"):
        yaml_config.add_grid("t", pts, {"alpha": [0.1]})
    with pytest.raises(ConfigError, match="--grid 'N' is also in t's sweep block"):
        yaml_config.add_grid("t", {"N": [2]}, {"N": [3]})


@pytest.mark.parametrize("changes, message", [
    ({"N": 0}, "config N=0 is invalid: allowed an integer >= 1"),
    ({"N": 2.5}, "config N=2.5 is invalid: allowed an integer >= 1"),
    ({"N": True}, "config N=True is invalid"),
    ({"delta": 0}, "config delta=0 is invalid: allowed a number with 0 < delta < 1"),
    ({"delta": 1.0}, "config delta=1.0 is invalid: allowed a number with 0 < delta < 1"),
    ({"lam": -0.1}, "config lam=-0.1 is invalid: allowed a number with 0 <= lam <= 1"),
    ({"lam": 1.5}, "config lam=1.5 is invalid: allowed a number with 0 <= lam <= 1"),
    ({"alpha": -1}, "config alpha=-1 is invalid: allowed a finite number > 0"),
    ({"alpha": "fast"}, "config alpha='fast' is invalid: allowed a finite number > 0"),
    ({"gamma": 0}, "config gamma=0 is invalid"),
    ({"horizon": 0}, "config horizon=0 is invalid: allowed an integer >= 1"),
    ({"seeds": 0}, "config seeds=0 is invalid: allowed an integer >= 1"),
    ({"seeds": "ten"}, "config seeds='ten' is invalid: allowed an integer >= 1"),
    ({"tasks": -5}, "config tasks=-5 is invalid: allowed an integer >= 1"),
    ({"chunk": 0}, "config chunk=0 is invalid: allowed an integer >= 1"),
    ({"keep": 0}, "config keep=0 is invalid: allowed an integer >= 1"),
    ({"checkpoint_every": 3}, "config checkpoint_every=3 is invalid: allowed a multiple of chunk=2"),
    ({"env": "mountaincar"}, "config env='mountaincar' is invalid: allowed one of ['cartpole-goal'"),
    ({"env_kwargs": {"sigma": 0.1}}, "config env_kwargs.sigma=0.1 is invalid: allowed keys ['mean', 's']"),
    ({"env_kwargs": [0.1]}, "config env_kwargs=[0.1] is invalid: allowed a mapping"),
    ({"env_kwargs": {"s": [1]}}, "env 'cartpole-goal': s=[1] is invalid: allowed a finite number"),
    ({"env_kwargs": {"s": True}}, "env 'cartpole-goal': s=True is invalid: allowed a finite number"),
    ({"env_kwargs": {"s": "abc"}}, "env 'cartpole-goal': s='abc' is invalid: allowed a finite number"),
    ({"method": "ppo"}, "config method='ppo' is invalid: allowed one of ['pblrl', 'single_task', 'maml'"),  # + plug-ins registered earlier
    ({"method": []}, "config method=[] is invalid"),
    ({"method": ["pblrl", "pblrl"]}, "a non-empty list of methods without repeats"),
    ({"alpah": 0.1}, "unknown key 'alpah' (did you mean 'alpha'?)"),
    ({"episodes": 10}, "config episodes=10 is invalid: allowed a mapping"),
    ({"episodes": {"cost": 2, "tune": 2}}, "unknown key 'episodes.tune'"),
    ({"episodes": {"cost": 0, "finetune": 2}}, "config cost_episodes=0 is invalid: allowed an integer >= 1 for method 'pblrl'"),
    ({"cost_episodes": 3}, "episodes.cost and cost_episodes both given"),
    ({"episodes": {"finetune": 3, "per_update": 2}}, "config finetune_episodes=3 is invalid: allowed a multiple of episodes_per_update=2"),
    ({"sweep": {"N": 25}}, "config sweep.N=25 is invalid: allowed a non-empty list"),
    ({"sweep": {"tasks": [1, 2]}}, "config sweep.tasks=[1, 2] is invalid: allowed a sweep over one of"),
    ({"sweep": {"N": [0, 25]}}, "[N=0]: config N=0 is invalid: allowed an integer >= 1"),
    ({"sweep": []}, "config sweep=[] is invalid: allowed a non-empty list of points"),
    ({"sweep": 3}, "config sweep=3 is invalid: allowed a mapping {key: [values, ...]}"),
    ({"sweep": [{"N": 2}, 5]}, "config sweep[1]=5 is invalid: allowed a mapping"),
    ({"sweep": [{"N": 2}, {"beta": 0.1}]}, "config sweep[1]={'beta': 0.1} is invalid: allowed a point with the keys of sweep[0]: ['N']"),
    ({"sweep": [{"N": [2, 3]}]}, "config sweep[0].N=[2, 3] is invalid: allowed one value"),
    ({"sweep": [{"N": 2, "beta": 0.1}, {"beta": 0.1, "N": 2}]}, "config sweep[1]={'beta': 0.1, 'N': 2} is invalid: allowed a point not already in the list"),
    ({"sweep": [{"tasks": 2}]}, "config sweep.tasks=2 is invalid: allowed a sweep over one of"),
    ({"sweep": [{"N": 2}, {"N": 0}]}, "[N=0]: config N=0 is invalid: allowed an integer >= 1"),
    ({"preset": "fast"}, "config preset='fast' is invalid: allowed one of ('default', 'paper')"),
    ({"hidden": [32, 0]}, "config hidden=[32, 0] is invalid: allowed a non-empty list of positive integers"),
    ({"meta_optimizer": "rmsprop"}, "config meta_optimizer='rmsprop' is invalid: allowed one of"),
])
def test_invalid_value_message(changes, message):
    with pytest.raises(ConfigError) as e:
        yaml_config.parse(_with(**changes), "bad.yaml")
    text = str(e.value)
    assert text.startswith("bad.yaml"), text
    assert message in text, text


def test_invalid_file_messages(tmp_path):
    with pytest.raises(ConfigError, match="no such config file"):
        yaml_config.load(str(tmp_path / "nope.yaml"))
    p = tmp_path / "list.yaml"
    p.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="the top level must be a mapping"):
        yaml_config.load(str(p))
    p.write_text("N: [1,\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        yaml_config.load(str(p))


def test_paper_preset():
    c = yaml_config.parse(_with(preset="paper", episodes={"cost": 2, "finetune": 2}), "t")
    c = c.runs[0].config
    assert (c.alpha, c.beta, c.meta_optimizer, c.grad_reduction, c.init) == (
        1e-4, 1e-4, "sgd", "sum", "paper")
    c = yaml_config.parse(_with(preset="paper", alpha=0.5), "t").runs[0].config
    assert c.alpha == 0.5  # explicit keys win over the preset


def _exp(name):
    return yaml_config.load(os.path.join(EXPERIMENTS, name))


def test_shipped_experiments():
    d = _exp("default.yaml")
    r = d.runs[0]
    assert not d.grouped and r.config.env == "cartpole-goal" and r.config.N == 10
    assert (r.seeds, r.tasks, r.config.cost_episodes, r.config.finetune_episodes,
            r.config.horizon) == (4, 200, 10, 10, 300)
    assert r.config.env_kwargs_dict["s"] == 0.1
    for name, env, kw, n in [("fig2a.yaml", "cartpole-goal", {"s": 0.1}, 25),
                             ("fig2b.yaml", "cartpole-goal", {"s": 0.5}, 50),
                             ("fig3a.yaml", "cartpole-mass", {"mean": 1.0, "std": 0.5}, 50),
                             ("fig3b.yaml", "cartpole-mass", {"mean": 1.0, "std": 1.0}, 50)]:
        e = _exp(name)
        assert [r.name for r in e.runs] == ["pblrl", "single_task", "maml"], name
        for r in e.runs:
            assert r.config.env == env and r.config.N == n and r.tasks == 2000, name
            assert r.seeds == 10, name
            for k, v in kw.items():
                assert r.config.env_kwargs_dict[k] == v, name
    for name, env, tasks in [("fig6a.yaml", "cartpole-goal", 2000),
                             ("fig6b.yaml", "lunarlander-goal", 2000),
                             ("fig6c.yaml", "swimmer-vel", 1000)]:
        e = _exp(name)
        assert [r.name for r in e.runs] == ["N=25", "N=50", "N=100"], name
        assert [r.config.N for r in e.runs] == [25, 50, 100], name
        for r in e.runs:
            assert (r.config.env, r.config.method, r.tasks, r.seeds) == (env, "pblrl", tasks, 10)


@pytest.mark.parametrize("name, env, n, tasks", [("fig4.yaml", "lunarlander-goal", 50, 2000),
                                                 ("fig5.yaml", "swimmer-vel", 25, 1000)])
def test_lunar_and_swimmer_experiments(name, env, n, tasks):
    from envs import registry

    assert env in registry.names()
    e = _exp(name)
    assert [r.name for r in e.runs] == ["pblrl", "single_task", "maml"]
    for r in e.runs:
        assert (r.config.env, r.config.N, r.tasks, r.config.horizon) == (env, n, tasks, 300)
        # The task arguments are accepted by the env itself (built lazily: no MJX compile here).
        assert set(r.config.env_kwargs_dict) <= set(registry.task_kwargs(env))


def test_cli_reports_invalid_config(tmp_path, capsys):
    from pblrl_jax import cli

    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(_with(delta=1.5)))
    rc = cli.main(["run", str(p), "--out", str(tmp_path / "out"), "--cache-dir", "off"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "config delta=1.5 is invalid: allowed a number with 0 < delta < 1" in err
    assert "Traceback" not in err
    assert not (tmp_path / "out").exists()
    rc = cli.main(["run", str(p), "--set", "delta=0.1", "lam=7", "--cache-dir", "off",
                   "--out", str(tmp_path / "out")])
    assert rc == 2 and "config lam=7 is invalid" in capsys.readouterr().err


def test_seed_groups_setting():
    base = {"env": "cartpole-goal", "seeds": 4, "tasks": 10}
    one = yaml_config.parse(dict(base, seed_groups=1), "t").runs[0]
    two = yaml_config.parse(dict(base, seed_groups=2), "t").runs[0]
    assert one.seed_groups == 1 and two.seed_groups == 2
    # Part of the identity only when used: runs made before the option keep their hash.
    assert "seed_groups" not in one.identity() and two.identity()["seed_groups"] == 2
    assert one.identity_hash() != two.identity_hash()
    with pytest.raises(ConfigError, match="config seed_groups=3 is invalid: allowed auto or a "
                                          "divisor"):
        yaml_config.parse(dict(base, seed_groups=3), "t")


def _drop_seeds(d, **kw):
    return {**{k: v for k, v in d.items() if k != "seeds"}, **kw}


def test_seed_ids_a_range_of_seeds(tmp_path):
    base = {"env": "cartpole-goal", "seeds": 10, "tasks": 10, "seed_groups": 1}
    plain = yaml_config.parse(base, "t").runs[0]
    r = yaml_config.parse(_drop_seeds(base, seed_ids="2:5"), "t").runs[0]
    assert (r.seeds, r.seed_range, list(r.seed_ids)) == (3, (2, 5), [2, 3, 4])
    assert r.to_dict()["seed_ids"] == "2:5" and r.identity()["seed_ids"] == "2:5"
    # Without a range, or with one from 0, the run (config.yaml, identity) is the plain one.
    assert "seed_ids" not in plain.to_dict() and "seed_ids" not in plain.identity()
    zero = yaml_config.parse({**base, "seeds": 3, "seed_ids": [0, 3]}, "t").runs[0]
    three = yaml_config.parse({**base, "seeds": 3}, "t").runs[0]
    assert zero.identity_hash() == three.identity_hash()
    # The stored config.yaml reads back the same range; YAML's 2:5 is not base-60 124.
    path = str(tmp_path / "config.yaml")
    runformat.dump_yaml(r.to_dict(), path)
    assert yaml_config.load_run_spec(path, stored=True).seed_range == (2, 5)
    (tmp_path / "e.yaml").write_text("env: cartpole-goal\ntasks: 10\nseed_ids: 2:5\n")
    assert yaml_config.load(str(tmp_path / "e.yaml")).runs[0].seed_range == (2, 5)
    assert yaml_config.parse_value("1:30") == "1:30"
    # A range given now (--seed-ids, --set) replaces the file's seeds; --seeds must agree.
    (tmp_path / "f.yaml").write_text("env: cartpole-goal\ntasks: 10\nseeds: 10\n")
    f = str(tmp_path / "f.yaml")
    assert yaml_config.load(f, settings={"seed_ids": "5:10"}).runs[0].seed_range == (5, 10)
    assert yaml_config.load(f, ["seed_ids=0:4"]).runs[0].seeds == 4
    with pytest.raises(ConfigError, match=r"seeds=3 and seed_ids=0:4 \(4 seeds\) disagree"):
        yaml_config.load(f, settings={"seed_ids": "0:4", "seeds": 3})


@pytest.mark.parametrize("bad", ["3:2", "2:2", "-1:2", "a:2", "1:2:3", "4", 4, [1], [2, 1.5]])
def test_bad_seed_ids_are_one_line_errors(bad):
    with pytest.raises(ConfigError, match=r"config seed_ids=.* is invalid: allowed A:B with "
                                          r"integers 0 <= A < B"):
        yaml_config.parse({"env": "cartpole-goal", "tasks": 10, "seed_ids": bad}, "t")
