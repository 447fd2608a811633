"""What a run directory's readers say about it: a config.yaml edited after the run was made
(`sed -i 's/^N: 2/N: 3/' DIR/config.yaml`) is named in one line by every reader, with the keys
that changed (info: a WARNING line, exit 2 with --strict; resume, export, compare, merge:
refused); `compare` of two configs says which keys differ; `info` lists only the options of
the run's own method. One tiny run (and one of another horizon) shared by the module."""

import json
import os
import shutil

import pytest
import yaml

from pblrl_jax import cli
from pblrl_jax.runs import metrics_store, rundir
from conftest import TINY  # noqa: E402


@pytest.fixture(scope="module")
def runs(env, tmp_path_factory):
    """(a finished run, the same config with horizon 10), both of the tiny config."""
    d = tmp_path_factory.mktemp("readers")
    cfg = d / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    a, b = str(d / "a"), str(d / "h10")
    assert cli.main(["run", str(cfg), "--out", a, "--quiet", "--no-plot"]) == 0
    assert cli.main(["run", str(cfg), "--out", b, "--quiet", "--no-plot",
                     "--set", "horizon=10"]) == 0
    return a, b


@pytest.fixture
def edited(runs, tmp_path):
    """A copy of the run whose config.yaml says N: 3 (the run was made with N: 2)."""
    out = str(tmp_path / "edited")
    shutil.copytree(runs[0], out)
    path = os.path.join(out, "config.yaml")
    text = open(path).read()
    assert "\nN: 2\n" in text
    open(path, "w").write(text.replace("\nN: 2\n", "\nN: 3\n"))
    return out


CHANGED = "config.yaml was edited after the run was made (N: 2 (checkpoint) -> 3 (config.yaml))"


def _one_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    return lines[0]


def test_info_warns_and_strict_refuses(edited, capsys):
    assert cli.main(["info", edited]) == 0
    out = capsys.readouterr().out
    assert f"WARNING:     {edited}/{CHANGED}" in out
    assert cli.main(["info", edited, "--strict"]) == 2
    captured = capsys.readouterr()
    assert "status:      finished" in captured.out  # the report is printed first
    assert CHANGED in _one_line(captured.err) and "(--strict)" in captured.err
    assert cli.main(["info", edited, "--json"]) == 0
    captured = capsys.readouterr()
    assert CHANGED in json.loads(captured.out)[0]["warning"] and CHANGED in captured.err


@pytest.mark.parametrize("argv", [["resume", "{d}"], ["export", "{d}"],
                                  ["compare", "{d}", "{a}"],
                                  ["merge", "{o}", "{d}", "{a}"]],
                         ids=["resume", "export", "compare", "merge"])
def test_readers_refuse_an_edited_config(runs, edited, tmp_path, capsys, argv):
    args = [x.format(d=edited, a=runs[0], o=str(tmp_path / "merged")) for x in argv]
    before = sorted(os.listdir(edited))
    assert cli.main(args + ["--quiet"] * (args[0] in ("resume", "merge"))) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("pblrl: error: ") and CHANGED in line, line
    assert sorted(os.listdir(edited)) == before and not os.path.exists(tmp_path / "merged")


def test_an_unedited_run_reads_as_before(runs, capsys):
    assert rundir.config_edited(runs[0]) is None
    assert metrics_store.load_metrics(runs[0])[1] == TINY["tasks"]
    assert cli.main(["resume", runs[0], "--quiet"]) == 0
    assert cli.main(["info", runs[0], "--strict"]) == 0
    assert "WARNING" not in capsys.readouterr().out


def test_compare_names_the_keys_that_differ(runs, capsys):
    a, b = runs
    assert cli.main(["compare", a, b]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[2] == "WARNING: the runs' configs differ: horizon: 20 (A) vs 10 (B)"
    assert cli.main(["compare", a, b, "--json"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["config_differences"] == [["horizon", 20, 10]]
    assert "horizon: 20 (A) vs 10 (B)" in _one_line(captured.err)
    assert cli.main(["compare", a, a]) == 0
    assert "WARNING" not in capsys.readouterr().out


def test_info_lists_only_the_methods_own_options(runs, capsys):
    stored = yaml.safe_load(open(os.path.join(runs[0], "config.yaml")))
    assert "maml_lr" in stored and stored["method"] == "pblrl"  # every config.yaml holds them
    assert cli.main(["info", runs[0]]) == 0
    config = capsys.readouterr().out.split("\nconfig:\n")[1]
    assert "maml_lr" not in config and "maml_order" not in config
    assert "  N: 2" in config and "  alpha:" in config
