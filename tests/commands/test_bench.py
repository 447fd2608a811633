"""`pblrl bench`: one end-to-end `--quick --json` run (three worker subprocesses, one compile in
all: the loop run loads the compile runs' cache), refused flags, and the pure helpers."""

import json
import math
import os

import pytest

from pblrl_jax import cli
from pblrl_jax.commands import bench
from pblrl_jax.runs.errors import ConfigError

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
EXPERIMENTS = os.path.join(REPO, "experiments")

pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")


def _positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def test_quick_json_has_every_figure(env, capsys):
    assert cli.main(["bench", "--quick", "--json", "--quiet"]) == 0
    out = capsys.readouterr().out
    r = json.loads(out)  # stdout holds the JSON object and nothing else
    assert r["backend"] and _positive(r["cores"])
    fam = r["families"]["cartpole-goal"]
    assert fam["config"]["method"] == "pblrl" and fam["seeds"] == [1] and fam["tasks"] == 2
    ours, ref = fam["env_step"]["ours"], fam["env_step"]["reference"]
    assert _positive(ours["steps_per_s"]) and ours["batch"] == 64
    assert ref["name"] == "gymnax CartPole-v1" and _positive(ref["steps_per_s"])
    (loop,) = fam["loop"]
    assert loop["seeds"] == 1 and loop["tasks"] == 2 and loop["seed_groups"] == 1
    for k in ("env_steps_per_s_taken", "tasks_per_s", "cpu_percent", "peak_rss_mib",
              "run_s", "start_to_first_task_s"):
        assert _positive(loop[k]), (k, loop[k])
    # Each task takes between 10 + 10 episodes of one step and of the full horizon.
    assert 2 * 20 <= loop["env_steps_taken"] <= 2 * 20 * 300
    assert loop["peak_rss_mib"] > 100  # jax + XLA alone take more than this
    # The roofline: the peak measured before and after, the loop's FLOP/s its steps x FLOPs.
    for when in ("before", "after"):
        assert r["peak"][when]["n"] == bench.PEAK_N_QUICK
        assert _positive(r["peak"][when]["flops_per_s"])
    assert fam["flops"] == bench.mlp_flops(4, (32, 32), 2)
    rl = loop["roofline"]
    assert rl["achieved_flops_per_s"] == pytest.approx(
        loop["env_steps_per_s_taken"] * fam["flops"]["per_env_step"])
    assert rl["fraction_of_peak"] == pytest.approx(
        rl["achieved_flops_per_s"] / r["peak"]["before"]["flops_per_s"])
    c = fam["compile"]
    for k in ("cold_s", "warm_s", "cold_start_to_first_task_s", "warm_start_to_first_task_s"):
        assert _positive(c[k]), (k, c[k])
    assert c["warm_s"] < c["cold_s"]  # the warm run loaded what the cold one compiled
    # The figure counts from the launch: it covers the warm run's imports, build and compile.
    w = c["warm"]
    assert c["warm_start_to_first_task_s"] > w["import_s"] + w["build_s"] + w["compile_s"]
    assert c["target_s"] == bench.TARGET_WARM_START_S and isinstance(c["meets_target"], bool)
    # The table is made from the same mapping.
    text = bench.format_report(r)
    assert "warm start to first task" in text and "gymnax CartPole-v1" in text
    assert "machine peak (f32 matmul" in text and "of the machine's peak" in text
    # A target is said to be met or missed, whichever holds.
    verdict = "met" if c["meets_target"] else "MISSED"
    assert f"target <= {bench.TARGET_WARM_START_S:g} s: {verdict}" in text
    c["meets_target"] = not c["meets_target"]
    assert f"s: {'MISSED' if verdict == 'met' else 'met'}" in bench.format_report(r)
    # CartPole declares no seconds-per-task target; a family that does gets it marked.
    assert loop["target_s_per_task"] is None and loop["meets_target"] is None
    assert loop["s_per_task"] == pytest.approx(1 / loop["tasks_per_s"])
    assert "s per task; target" not in text
    loop.update(target_s_per_task=0.5, meets_target=False)
    assert f"{loop['s_per_task']:.3g} s per task; target <= 0.5 s: MISSED" in bench.format_report(r)


@pytest.mark.parametrize("argv, says", [
    (["--env", "nope"], ["--env 'nope' is invalid", "cartpole-goal", "swimmer-vel"]),
    (["--env", "cartpole-goal,nope"], ["--env 'nope' is invalid"]),
    (["--seeds", "1", "0"], ["--seeds 0 is invalid: allowed an integer >= 1"]),
    (["--tasks", "0"], ["--tasks 0 is invalid"]),
    (["--seed-groups", "x"], ["--seed-groups 'x' is invalid: allowed an integer >= 1 or auto"]),
    (["--seed-groups", "3", "--seeds", "1", "6"],
     ["--seed-groups=3 is invalid: allowed auto or a divisor of the 1 seeds (1) (with --seeds 1"]),
    (["--method", "nope"], ["method='nope' is invalid", "pblrl"]),
    (["--set", "alpah=1"], ["unknown key 'alpah'"]),
    (["--config", "no/such.yaml"], ["no/such.yaml: no such config file"]),
])
def test_bad_flags_exit_2_with_one_line(argv, says, capsys):
    assert cli.main(["bench", *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("pblrl: error: "), err
    for s in says:
        assert s in err, err


def test_plan_sizes_and_config():
    p = bench.make_plan(["cartpole-goal", "swimmer-vel,cartpole-goal"], seed_groups="auto",
                        overrides=["env_kwargs.s=0.5", "N=20"])
    cart, swim = p.families
    assert (cart.env, swim.env) == ("cartpole-goal", "swimmer-vel") and p.seed_groups == "auto"
    assert (cart.seeds, cart.tasks, cart.chunk, cart.env_batch) == ((1, 10, 100), 20, 20, 1024)
    assert swim.seeds == (1, 10) and swim.env_batch < cart.env_batch  # a slow family's sizes
    # Sizes, reference and target are the family's own (envs: `BenchHints`).
    assert cart.reference == ("gymnax", "CartPole-v1") and cart.task_seconds is None
    assert swim.reference == ("gymnasium", "Swimmer-v5") and swim.task_seconds is None  # MJX
    lunar = bench.make_plan(["lunarlander-goal"]).families[0]
    assert (lunar.env_batch, lunar.tasks, lunar.task_seconds) == (256, 10, (10, 0.5))
    # The task arguments belong to the config's own env; every family keeps N.
    assert cart.doc["env_kwargs"] == {"s": 0.5} and "env_kwargs" not in swim.doc
    assert cart.doc["N"] == swim.doc["N"] == 20
    # An experiment file: its config, not its seeds and tasks; one method, no sweep.
    d = bench.make_plan(None, config_path=os.path.join(EXPERIMENTS, "default.yaml")).families[0]
    assert (d.env, d.seeds, d.tasks, d.doc["N"]) == ("cartpole-goal", (1, 10, 100), 20, 10)
    fig2a = os.path.join(EXPERIMENTS, "fig2a.yaml")
    assert bench.make_plan(None, config_path=fig2a, method="maml").families[0].doc[
        "method"] == "maml"
    with pytest.raises(ConfigError, match="is a list: pblrl bench measures one config"):
        bench.make_plan(None, config_path=fig2a)
    with pytest.raises(ConfigError, match="--set sweep=null"):
        bench.make_plan(None, config_path=os.path.join(EXPERIMENTS, "fig6a.yaml"))
    q = bench.make_plan(None, quick=True, tasks=3, method="single_task").families[0]
    assert (q.env, q.seeds, q.tasks, q.chunk, q.env_batch) == ("cartpole-goal", (1,), 3, 1, 64)
    assert q.doc["method"] == "single_task"


def test_plan_keeps_parallel_tasks_blocks_whole():
    # Fig 5's config runs tasks in blocks of parallel_tasks = 25: the sizes are whole blocks
    # (the compile runs are one block), and a --tasks or --chunk that splits one is refused.
    fig5 = os.path.join(EXPERIMENTS, "fig5.yaml")
    s = bench.make_plan(None, config_path=fig5, method="pblrl").families[0]
    assert (s.env, s.unit, s.tasks, s.chunk) == ("swimmer-vel", 25, 25, 25)
    assert s.task_seconds == (10, 1.6)  # the C backend's target (fig5.yaml: backend mujoco)
    q = bench.make_plan(None, config_path=fig5, method="pblrl", quick=True,
                        overrides=["parallel_tasks=5"]).families[0]
    assert (q.unit, q.tasks, q.chunk) == (5, 5, 5)
    assert bench.make_plan(None, config_path=fig5, method="pblrl", tasks=50,
                           chunk=25).families[0].tasks == 50
    for flag in ("tasks", "chunk"):
        with pytest.raises(ConfigError, match=f"--{flag}=10 is invalid for swimmer-vel: the "
                                              "config's parallel_tasks=25 needs a multiple of 25"):
            bench.make_plan(None, config_path=fig5, method="pblrl", **{flag: 10})


def test_helpers():
    assert bench.split_names(["a,b", "b", " c "]) == ["a", "b", "c"]
    assert [bench.fmt_rate(x) for x in (12_345_678, 45_200, 93.61, None, float("nan"))] == [
        "12.3M", "45.2k", "93.6", "n/a", "n/a"]


def test_help(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["bench", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "examples:" in out and "pblrl bench --quick --json" in out


def test_worker_errors_come_back_as_one_line():
    """A config error inside a worker subprocess comes back as the same ConfigError (exit 2)."""
    payload = {"doc": {"N": 0}, "source": "bench-test", "seeds": 1, "tasks": 1, "chunk": 1,
               "seed_groups": 1, "cache_dir": "off"}
    with pytest.raises(ConfigError, match=r"^bench-test: config N=0 is invalid"):
        bench.spawn(payload)


def test_mlp_flops_match_xla_cost_analysis():
    """The roofline's FLOPs per step against XLA's own count of the reference-kernel policy:
    the forward exactly; forward + backward per step (the gradient of the sum of T steps'
    log-probabilities, over T, as an episode's gradient is taken) within 15% (XLA counts the
    activations' elementwise work, which `mlp_flops` leaves out)."""
    import jax
    import jax.numpy as jnp

    from pblrl_jax.core.policy import make_policy

    def flops(f, *args):
        ca = jax.jit(f).lower(*args).compile().cost_analysis()
        return (ca[0] if isinstance(ca, list) else ca)["flops"]

    for obs_dim, kind, act, hidden in ((4, "discrete", 2, (32, 32)),
                                       (8, "continuous", 2, (32, 32)), (8, "discrete", 4, (64,))):
        p = make_policy(obs_dim, kind, act, hidden, kernels="reference")
        theta, obs = p.init_theta(jax.random.PRNGKey(0)), jnp.ones((obs_dim,))
        m = bench.mlp_flops(obs_dim, hidden, act)
        fwd_xla = flops(p.head, theta, obs)
        if kind == "discrete":
            assert m["forward"] == fwd_xla
        else:  # the Gaussian head's log-std broadcast adds no FLOPs of note
            assert abs(m["forward"] - fwd_xla) <= act
        T = 64
        batch = jnp.ones((T, obs_dim)) * jnp.arange(T)[:, None]
        acts = jnp.zeros((T, act)) if kind == "continuous" else jnp.ones((T,), jnp.int32)
        both = flops(jax.grad(lambda t: p.log_prob(p.head(t, batch), acts).sum()), theta) / T
        assert abs(m["per_env_step"] - both) / both < 0.15, (m, both)


def test_roofline_and_peak():
    r = bench.roofline(1e11, 7000.0, 1e6)
    assert r["achieved_flops_per_s"] == 7e9 and r["fraction_of_peak"] == pytest.approx(0.07)
    p = bench.peak_flops(64, reps=2)
    assert p["n"] == 64 and _positive(p["flops_per_s"])
    assert p["flops_per_s"] >= p["mean_flops_per_s"] > 0  # the best call, and the mean


def _rows(text: str) -> set:
    """The table's row names (its `what` column, digits as #) and its other lines' starts."""
    import re

    out = set()
    for line in text.splitlines():
        if line.startswith("  "):
            out.add(re.sub(r"\d+", "#", re.split(r"\s{2,}", line.strip())[0]))
        elif line.strip():
            out.add(re.sub(r"\d+", "#", line.strip().split(":")[0].split(",")[0]))
    return out


@pytest.mark.unit
def test_runner_shows_every_row_the_table_has():
    """docs/RUNNER.md's real output of `pblrl bench --quick` has the rows `format_report` makes
    of a one-seed-count result (the roofline's included), and no others."""
    import os
    import re

    loop = {"seeds": 1, "seed_groups": 1, "env_steps_per_s_taken": 7e3, "tasks_per_s": 15.0,
            "peak_rss_mib": 390.0, "cpu_percent": 20.0, "target_s_per_task": None,
            "roofline": {"achieved_flops_per_s": 5e7, "fraction_of_peak": 0.001}}
    fam = {"config": {"env_kwargs": {"mean": 0.0, "s": 0.1}, "method": "pblrl", "horizon": 300,
                      "cost_episodes": 10, "finetune_episodes": 10}, "tasks": 2, "chunk": 1,
           "env_step": {"ours": {"batch": 64, "steps": 50, "steps_per_s": 8e5},
                        "reference": {"name": "gymnax CartPole-v1", "steps_per_s": 6e5,
                                      "note": "64 envs x 50 steps, same scan"}},
           "loop": [loop], "flops": {"per_env_step": 7170, "forward": 2500},
           "compile": {"seeds": 1, "chunk": 1, "cold_s": 50.0, "warm_s": 8.0,
                       "warm_start_to_first_task_s": 22.0, "target_s": 5.0,
                       "meets_target": False}}
    peak = {"n": 256, "reps": 5, "flops_per_s": 4.8e10}
    result = {"backend": "cpu", "device": "cpu", "devices": 1, "cores": 2, "load_avg_1m": 13.0,
              "load_avg_1m_end": 14.8, "jax": "0.10.2", "peak": {"before": peak, "after": peak},
              "families": {"cartpole-goal": fam}}
    doc = open(os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(
        os.path.abspath(__file__)))), "docs", "RUNNER.md")).read()
    block = re.search(r"Real output of `pblrl bench --quick`[^`]*?:\n\n((?:    [^\n]*\n|\n)+?)"
                      r"\n\S", doc).group(1)
    shown = "\n".join(line[4:] for line in block.splitlines())
    assert _rows(shown) == _rows(bench.format_report(result))
