"""`--json` is JSON: the stdout of every command that has the flag (info, compare, certify,
render, bench, list) parses with `json.loads` on every kind of family (CartPole, LunarLander,
Swimmer on MuJoCo C, a gymnax env), whatever a dependency prints on the way (MuJoCo's MJX prints
"Failed to import warp" on stdout when Swimmer is imported: `runs.console.routed` sends it to
stderr). Each command runs in a fresh interpreter, as a user runs it, so that imports happen
inside it; one tiny run per family is shared by the module.
"""

import json
import os
import subprocess
import sys

import pytest
import yaml

from pblrl_jax import cli

TINY = {"method": "pblrl", "N": 2, "seeds": 2, "tasks": 4, "chunk": 2, "checkpoint_every": 2,
        "horizon": 20, "seed_groups": 1, "episodes": {"cost": 2, "finetune": 2, "per_update": 2}}
FAMILIES = {
    "cartpole": {"env": "cartpole-goal", "env_kwargs": {"s": 0.1}},
    "lunarlander": {"env": "lunarlander-goal"},
    "swimmer": {"env": "swimmer-vel", "env_kwargs": {"backend": "mujoco"}},
    "gymnax": {"env": "gymnax/Pendulum-v1", "task": {"m": {"uniform": [0.5, 1.5]}}},
}


def _pblrl(env, *args, timeout=900):
    """`pblrl ARGS` in a fresh interpreter: (returncode, stdout, stderr)."""
    p = subprocess.run([sys.executable, "-m", "pblrl_jax.cli", *args], env=env, text=True,
                       capture_output=True, timeout=timeout)
    return p.returncode, p.stdout, p.stderr


def _json(env, *args):
    rc, out, err = _pblrl(env, *args, "--json")
    assert rc == 0, err[-2000:]
    return json.loads(out)  # stdout holds the JSON and nothing else


@pytest.fixture(scope="module", params=list(FAMILIES))
def family_run(request, env, tmp_path_factory):
    """(family name, its config file, a finished tiny run of it), made in process."""
    name = request.param
    d = tmp_path_factory.mktemp(name)
    cfg = d / f"{name}.yaml"
    cfg.write_text(yaml.safe_dump(dict(TINY, **FAMILIES[name])))
    out = str(d / "run")
    assert cli.main(["run", str(cfg), "--out", out, "--quiet", "--no-plot"]) == 0
    return name, str(cfg), out


def test_info_and_compare_json(env, family_run):
    name, _, run = family_run
    (d,) = _json(env, "info", run)
    assert d["status"] == "finished" and d["progress"]["tasks_done"] == TINY["tasks"]
    c = _json(env, "compare", run, run)
    assert c["tasks"] == TINY["tasks"] and c["config_differences"] == []


def test_certify_json(env, family_run):
    name, _, run = family_run
    seeds = _json(env, "certify", run, "--tasks", "4", "--samples", "2", "--span", "off",
                  "--seed-groups", "1")
    assert [s["seed"] for s in seeds] == [0, 1], seeds


def test_render_json(env, family_run, tmp_path):
    name, _, run = family_run
    gif = str(tmp_path / f"{name}.gif")
    r = _json(env, "render", run, "--out", gif, "--horizon", "5", "--frames", "2")
    assert r["out"] == gif and os.path.getsize(gif) > 0


@pytest.mark.parametrize("name", ["cartpole"] + [pytest.param(n, marks=pytest.mark.slow)
                                                 for n in FAMILIES if n != "cartpole"])
def test_bench_json(env, name, tmp_path):
    """`bench --quick` of the family's config: three measuring subprocesses, 1-2 minutes a
    family on the loaded 2-core machine, so the families but CartPole's are marked slow."""
    cfg = tmp_path / f"{name}.yaml"
    cfg.write_text(yaml.safe_dump(dict(TINY, **FAMILIES[name])))
    r = _json(env, "bench", "--quick", "--quiet", "--config", str(cfg))
    (fam,) = r["families"].values()
    assert fam["config"]["env"] == FAMILIES[name]["env"] and fam["loop"]


def test_list_json(env):
    d = _json(env, "list")
    assert {"cartpole-goal", "swimmer-vel"} <= {f["name"] for f in d["families"]}
    assert {"pblrl", "maml"} <= {m["name"] for m in d["methods"]}
    assert "default" in {e["name"] for e in d["experiments"]}


@pytest.mark.unit
def test_stdout_holds_the_result_alone_whatever_a_dependency_prints(tmp_path):
    """A dependency's print and a C library's write to fd 1 during a command go to stderr;
    the command's result (`console.result`, or a print of a command module) to stdout."""
    script = tmp_path / "noisy.py"
    script.write_text(
        "import os, sys\n"
        "from pblrl_jax.runs import console\n"
        "def command(a):\n"
        "    print('Failed to import warp: a dependency')\n"  # this module is no command's
        "    os.write(1, b'a C library on fd 1\\n')\n"
        "    console.result('{\"ok\": true}')\n"
        "    return 0\n"
        "with console.routed():\n"
        "    rc = command(None)\n"
        "print('after')\n"
        "sys.exit(rc)\n")
    p = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout == '{"ok": true}\nafter\n'
    assert "Failed to import warp" in p.stderr and "a C library on fd 1" in p.stderr
