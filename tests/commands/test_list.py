"""`pblrl list`: every registered family and method and every experiment file, each with a
one-line description and its options (the defaults where they are defined)."""

import glob
import os

import pytest

from envs import registry
from pblrl_jax import cli
from pblrl_jax.core import methods

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.mark.unit
def test_list_names_every_family_method_and_experiment(capsys, monkeypatch):
    monkeypatch.chdir(ROOT)
    assert cli.main(["list"]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    for name in registry.names():
        row = next(ln for ln in lines if ln.startswith(f"  {name} "))
        assert len(row.split(None, 1)) == 2, row  # a description beside the name
    assert "options: s=0.1, mean=0.0" in out  # cartpole-goal's signature defaults
    for name, m in methods.REGISTRY.items():
        assert any(ln.startswith(f"  {name} ") for ln in lines), name
    assert "options: maml_lr=0.1, maml_order=2" in out
    files = sorted(glob.glob(os.path.join(ROOT, "experiments", "*.yaml")))
    assert f"experiments ({len(files)}):" in out
    assert "  fig5 " in out and "Fig. 5 Swimmer-Vel" in out and "parallel_tasks=25" in out
    assert all("\n" not in ln for ln in lines)  # one line each


@pytest.mark.unit
def test_list_of_one_kind_and_a_bad_one(capsys, tmp_path):
    (tmp_path / "mine.yaml").write_text("description: my experiment\nenv: cartpole-goal\nN: 5\n")
    assert cli.main(["list", "experiments", "--dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("experiments (1):") and "mine  my experiment" in out
    assert "options: env=cartpole-goal, N=5" in out and "families" not in out
    assert cli.main(["list", "nope"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("pblrl: error: pblrl list 'nope' is invalid: allowed any of "
                   "['families', 'methods', 'experiments']")
