"""Values given on the command line (`--seeds`, `--tasks`, `--set KEY=V`, ...): a bad one is
blamed on its flag, not on the experiment file; and `--tasks` works on every experiment file,
the file's `parallel_tasks` (how many of a window's tasks run side by side: a batching choice)
fitted to it and said in one line. Parse level: nothing runs or compiles."""

import glob
import math
import os

import pytest

from pblrl_jax.runs import experiment_file as yaml_config
from pblrl_jax.runs.errors import ConfigError

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
FILES = sorted(glob.glob(os.path.join(REPO, "experiments", "*.yaml")))


def _windows(exp) -> list:
    return sorted({s.config.N for s in exp.runs})


@pytest.mark.unit
@pytest.mark.parametrize("path", FILES, ids=[os.path.basename(p) for p in FILES])
def test_tasks_works_on_every_experiment_file(path):
    windows = _windows(yaml_config.load(path))
    smallest, every = windows[0], math.lcm(*windows)
    for tasks in sorted({1, 10, smallest, every}):
        exp = yaml_config.load(path, settings={"tasks": tasks, "seeds": 1})
        for spec in exp.runs:
            b = spec.config.parallel_tasks
            assert spec.tasks == tasks and spec.seeds == 1
            assert tasks % b == 0 and spec.chunk % b == 0 and spec.config.N % b == 0, spec.name
            assert spec.checkpoint_every % spec.chunk == 0
        lowered = [s for s in exp.runs if s.config.parallel_tasks != exp.doc.get(
            "parallel_tasks", 1)]
        # A lowered parallel_tasks is said, in one line per change, naming the key.
        assert bool(lowered) == bool(exp.notes), (tasks, exp.notes)
        for note in exp.notes:
            assert "parallel_tasks" in note and "\n" not in note


@pytest.mark.unit
def test_fig5_at_ten_tasks_runs_blocks_of_five_and_says_so():
    fig5 = os.path.join(REPO, "experiments", "fig5.yaml")
    exp = yaml_config.load(fig5, settings={"tasks": 10})
    assert {s.config.parallel_tasks for s in exp.runs} == {5}
    (note,) = exp.notes
    assert "parallel_tasks 25 -> 5" in note and "tasks=10" in note
    # Given on the command line itself, parallel_tasks is not changed: the flag is named.
    with pytest.raises(ConfigError) as e:
        yaml_config.load(fig5, ["parallel_tasks=25"], {"tasks": 10})
    assert str(e.value) == "--tasks 10 is invalid: allowed a multiple of parallel_tasks=25"
    # A --chunk that the file's checkpoint spacing is no multiple of: the spacing rounded up.
    exp = yaml_config.load(os.path.join(REPO, "experiments", "fig6c.yaml"), ["chunk=10"])
    assert {(s.chunk, s.checkpoint_every, s.config.parallel_tasks) for s in exp.runs} == {
        (10, 30, 5)}
    assert any("checkpoint_every 25 -> 30" in n for n in exp.notes)


@pytest.fixture
def tiny(tmp_path):
    p = tmp_path / "tiny.yaml"
    p.write_text("env: cartpole-goal\nN: 2\nseeds: 2\ntasks: 8\nchunk: 2\n")
    return str(p)


@pytest.mark.unit
@pytest.mark.parametrize("overrides, settings, message", [
    ([], {"seeds": 0}, "--seeds 0 is invalid: allowed an integer >= 1"),
    ([], {"tasks": 0}, "--tasks 0 is invalid: allowed an integer >= 1"),
    ([], {"keep": 0}, "--keep 0 is invalid: allowed an integer >= 1"),
    ([], {"seed_groups": 3}, "--seed-groups 3 is invalid: allowed auto or a divisor of seeds=2"),
    ([], {"chunk": 3, "checkpoint_every": 4},
     "--checkpoint-every 4 is invalid: allowed a multiple of chunk=3"),
    (["N=0"], {}, "--set N=0: config N=0 is invalid: allowed an integer >= 1"),
    (["seeds=0"], {}, "--set seeds=0: config seeds=0 is invalid: allowed an integer >= 1"),
    (["episodes.cost=0"], {}, "--set episodes.cost=0: config cost_episodes=0 is invalid"),
    ([], {"seeds": 3, "seed_ids": "0:2"},
     "--seeds 3, --seed-ids 0:2: seeds=3 and seed_ids=0:2 (2 seeds) disagree"),
])
def test_a_bad_command_line_value_names_its_flag(tiny, overrides, settings, message):
    with pytest.raises(ConfigError) as e:
        yaml_config.load(tiny, overrides, settings)
    assert str(e.value).startswith(message), str(e.value)
    assert "tiny.yaml" not in str(e.value)


@pytest.mark.unit
def test_a_bad_value_in_the_file_names_the_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("env: cartpole-goal\nseeds: 0\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: config seeds=0 is invalid"):
        yaml_config.load(str(p), settings={"tasks": 4})
    p.write_text("env: cartpole-goal\nN: 0\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: config N=0 is invalid"):
        yaml_config.load(str(p), ["alpha=0.01"])
