"""`pblrl certify` and `pblrl sweep` on tiny runs."""

import json
import os

import numpy as np
import pytest
import yaml

from pblrl_jax.runs import metrics_store, rundir

from pblrl_jax import cli
from pblrl_jax.analysis.certify import FIELDS, SPAN_FIELDS

pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")

TINY_DELTA = 0.01  # Config's default
TINY = {
    "env": "cartpole-goal", "env_kwargs": {"s": 0.1}, "method": "pblrl", "N": 2,
    "seeds": 2, "tasks": 6, "chunk": 3, "horizon": 20,
    "episodes": {"cost": 2, "finetune": 2, "per_update": 2},
}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("g")
    p = d / "tiny.yaml"
    p.write_text(yaml.safe_dump(TINY))
    run_dir = str(d / "run")
    assert cli.main(["run", str(p), "--out", run_dir, "--quiet", "--no-plot",
                     "--cache-dir", "off"]) == 0
    return str(p), run_dir, d


def test_certify_writes_every_field(tiny, capsys):
    _, run_dir, _ = tiny
    assert cli.main(["certify", run_dir, "--tasks", "20", "--samples", "3", "--json",
                     "--cache-dir", "off"]) == 0
    printed = json.loads(capsys.readouterr().out)  # one object per seed
    with open(os.path.join(run_dir, "certificate.json")) as f:
        cert = json.load(f)
    assert cert["seeds"] == printed
    assert cert["tasks_done"] == 6 and cert["heldout_tasks"] == 20 and len(cert["seeds"]) == 2
    parts = cert["part_seconds"]
    assert set(parts) == {"heldout", "posterior", "span"} and min(parts.values()) > 0
    assert sum(parts.values()) <= cert["seconds"]
    for s in cert["seeds"]:
        assert set(s) == set(FIELDS) | set(SPAN_FIELDS) | {"tasks_done"}
        # Spans of N, 2N (5N > 6 tasks); span N's prior is the last window's, as posterior_bound's
        assert [r["tasks"] for r in s["span_candidates"]] == [2, 4]
        assert s["span_delta"] == pytest.approx(TINY_DELTA / 2)
        assert s["bound_klinv"] <= s["bound_sqrt"]
        assert s["posterior_samples_per_task"] == 3
        # A 2-task window certifies nothing, and says so (in the JSON and the table).
        assert s["vacuous"] is True
    for key in ("posterior_bound", "posterior_return_guarantee", "test_bound_pk", "vacuous",
                "union", "statement", "joint_statements", "heldout_below", "heldout_cost_se"):
        assert key in cert["terms"]
    # Without --joint the file still says what all its statements together are worth.
    assert {x["name"] for x in cert["joint_statements"]} >= {"span_bound", "posterior_bound"}
    assert cert["joint_confidence"] == pytest.approx(
        1 - sum(x["budget"] for x in cert["joint_statements"]))
    assert cli.main(["certify", run_dir, "--tasks", "20", "--samples", "3",
                     "--cache-dir", "off"]) == 0
    table = capsys.readouterr().out
    rows = [r for r in table.splitlines() if r.strip().startswith(("0 ", "1 "))]
    assert len(rows) == 6 and all("vacuous" in r and "VACUOUS" in r for r in rows[:4])
    assert "a sanity check, not a test" in table and "clipped_return" not in table
    # And the bounds figure picks it up.
    out = os.path.join(os.path.dirname(run_dir), "p.png")
    assert cli.main(["plot", run_dir, "--out", out]) == 0
    assert os.path.getsize(out.replace(".png", "_bounds.png")) > 1000


def test_certify_all_checkpoints(tiny, capsys):
    """--all: one certificate per kept checkpoint past the first meta update, all plotted."""

    _, run_dir, _ = tiny
    steps = [s for s in rundir.checkpoint_steps(run_dir) if s >= TINY["N"]]
    assert len(steps) >= 2, steps
    assert cli.main(["certify", run_dir, "--all", "--tasks", "10", "--json",
                     "--cache-dir", "off"]) == 0
    printed = json.loads(capsys.readouterr().out)  # one object per seed and checkpoint
    certs = rundir.read_certificates(run_dir)
    assert sorted({s["tasks_done"] for s in printed}) == steps and len(printed) == 2 * len(steps)
    assert [c["tasks_done"] for c in certs][-len(steps):] == steps
    for c in certs[-len(steps):]:
        assert c["last_meta_task"] == (c["tasks_done"] // TINY["N"]) * TINY["N"]
        assert c["union_windows"] == 1 and c["delta"] == c["delta_requested"]
    # The same held-out tasks at every checkpoint, different P: the costs differ.
    assert printed[0]["heldout_cost"] != printed[-1]["heldout_cost"]
    with open(os.path.join(run_dir, "certificate.json")) as f:
        assert json.load(f)["seeds"] == printed[-2:]
    # --union: K windows, each at delta / K.
    assert cli.main(["certify", run_dir, "--all", "--union", "--tasks", "10", "--samples", "2",
                     "--json", "--cache-dir", "off"]) == 0
    union = json.loads(capsys.readouterr().out)
    assert all(s["delta"] == pytest.approx(TINY_DELTA / len(steps)) for s in union)
    assert cli.main(["certify", run_dir, "--union", "--cache-dir", "off"]) == 2
    assert "--union applies to --all" in capsys.readouterr().err
    out = os.path.join(os.path.dirname(run_dir), "all.png")
    assert cli.main(["plot", run_dir, "--out", out]) == 0
    assert os.path.getsize(out.replace(".png", "_bounds.png")) > 1000
    with pytest.raises(SystemExit) as e:  # argparse: --all and --step exclude each other
        cli.main(["certify", run_dir, "--all", "--step", "6"])
    assert e.value.code == 2 and "not allowed with argument" in capsys.readouterr().err


def test_certify_errors(tiny, capsys):
    _, run_dir, d = tiny
    assert cli.main(["certify", str(d / "nope"), "--cache-dir", "off"]) == 2
    assert "not a pblrl run directory" in capsys.readouterr().err
    assert cli.main(["certify", run_dir, "--delta", "2", "--cache-dir", "off"]) == 2
    assert "--delta=2.0" in capsys.readouterr().err


def test_sweep_writes_runs_equal_to_separate_runs(tiny, capsys):
    cfg, run_dir, d = tiny
    out = str(d / "sweep")
    assert cli.main(["sweep", cfg, "--grid", "N=2,3", "--out", out, "--quiet", "--no-plot",
                     "--cache-dir", "off"]) == 0
    runs = rundir.find_runs(out)
    assert [os.path.basename(r) for r in runs] == ["N=2", "N=3"]
    # The N=2 point is the same experiment as the plain run.
    m_sweep, n = metrics_store.load_metrics(runs[0])
    m_run, _ = metrics_store.load_metrics(run_dir)
    assert n == 6
    for k in m_run:
        np.testing.assert_allclose(m_sweep[k], m_run[k], rtol=1e-5, atol=1e-6, err_msg=k)
    assert yaml.safe_load(open(os.path.join(runs[1], "config.yaml")))["N"] == 3
    # Refuses to overwrite; rejects an untraced key.
    assert cli.main(["sweep", cfg, "--grid", "N=2", "--out", out, "--quiet"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert cli.main(["sweep", cfg, "--grid", "horizon=5,6", "--out", str(d / "s2")]) == 2
    assert "cannot be swept" in capsys.readouterr().err


def test_sweep_runs_a_list_of_points(tiny, capsys):
    """A `sweep:` list (a design, not a grid) runs its points as given; its first point is the
    plain run's config, so its metrics are the plain run's."""
    _, run_dir, d = tiny
    p = d / "design.yaml"
    p.write_text(yaml.safe_dump(dict(TINY, sweep=[{"N": 2, "beta": 0.03},
                                                 {"N": 3, "beta": 0.01}])))
    out = str(d / "design")
    assert cli.main(["sweep", str(p), "--out", out, "--quiet", "--no-plot",
                     "--cache-dir", "off"]) == 0
    runs = rundir.find_runs(out)
    assert [os.path.basename(r) for r in runs] == ["N=2,beta=0.03", "N=3,beta=0.01"]
    m_sweep, _ = metrics_store.load_metrics(runs[0])
    m_run, _ = metrics_store.load_metrics(run_dir)
    for k in m_run:
        np.testing.assert_allclose(m_sweep[k], m_run[k], rtol=1e-5, atol=1e-6, err_msg=k)
    second = yaml.safe_load(open(os.path.join(runs[1], "config.yaml")))
    assert (second["N"], second["beta"]) == (3, 0.01)
    with open(os.path.join(runs[1], "summary.json")) as f:
        assert json.load(f)["sweep_point"] == {"N": 3, "beta": 0.01}
    # The stored experiment.yaml holds the list, and --grid crosses it (a clash is refused).
    assert yaml.safe_load(open(os.path.join(out, "experiment.yaml")))["sweep"] == [
        {"N": 2, "beta": 0.03}, {"N": 3, "beta": 0.01}]
    assert cli.main(["sweep", str(p), "--grid", "beta=0.1", "--out", str(d / "d2"),
                     "--quiet"]) == 2
    assert "--grid 'beta' is also in" in capsys.readouterr().err


# The probabilistic steps of each statement a file holds (docs/GUARANTEES.md, "One
# accounting"): each step fails with probability at most the statement's delta.
STEPS = {"span_bound": 2, "posterior_bound": 2, "test_bound_pk": 1, "heldout_test_bound": 1,
         "posterior_heldout_test_bound": 1}


def _counted(cert, spans: bool) -> float:
    """1 - the failure budget of every statement of `cert`, counted from its seeds and windows."""
    n = len(cert["seeds"]) * cert["union_windows"]
    kinds = [k for k in STEPS if spans or k != "span_bound"]
    for k in kinds:  # every counted statement is one the file's seeds hold
        assert all(k in x for x in cert["seeds"]), k
    return 1 - sum(STEPS[k] for k in kinds) * cert["delta"] * n


def test_certify_joint_and_union_accounting(tiny, capsys):
    """--joint: each seed at delta / S; with --all --union each window of each seed at
    delta / (K S): the headline statements then hold together at 1 - 2 delta, and the file
    counts the budget of every statement it holds (span and posterior 2 delta each, the three
    test-set bounds delta each, per seed and window)."""
    from pblrl_jax.commands.certify import statement_delta

    _, run_dir, _ = tiny
    assert statement_delta(0.01) == 0.01 and statement_delta(0.01, 3) == pytest.approx(0.01 / 3)
    assert statement_delta(0.01, 3, 10, joint=True) == pytest.approx(0.01 / 30)
    assert statement_delta(0.01, 1, 10, joint=False) == 0.01
    assert cli.main(["certify", run_dir, "--tasks", "10", "--samples", "2", "--joint",
                     "--span", "2", "--cache-dir", "off"]) == 0
    table = capsys.readouterr().out
    with open(os.path.join(run_dir, "certificate.json")) as f:
        cert = json.load(f)
    assert cert["delta"] == pytest.approx(TINY_DELTA / 2) and cert["joint_seeds"] == 2
    assert cert["joint_headline_confidence"] == pytest.approx(1 - 2 * TINY_DELTA)
    assert cert["joint_confidence"] == pytest.approx(_counted(cert, spans=True))
    assert cert["joint_confidence"] < cert["joint_headline_confidence"]
    budgets = {x["name"]: x["budget"] for x in cert["joint_statements"]}
    assert budgets["span_bound"] == pytest.approx(2 * 2 * TINY_DELTA / 2)
    assert budgets["bound_klinv_mc"] == 0  # holds on test_bound_pk's event
    assert (f"the 2 headline statements hold at once with probability >= "
            f"{cert['joint_headline_confidence']:g}") in table
    assert f"every statement of this file (span_bound {budgets['span_bound']:.3g}" in table
    assert f"at once with probability >= {cert['joint_confidence']:g}" in table
    for s in cert["seeds"]:
        assert [r["tasks"] for r in s["span_candidates"]] == [2]
        assert s["span_delta"] == pytest.approx(TINY_DELTA / 2)  # one candidate: no split
        assert s["statement_confidence"] == pytest.approx(1 - 2 * cert["delta"])
    steps = [k for k in rundir.checkpoint_steps(run_dir) if k >= TINY["N"]]  # past a meta update
    assert cli.main(["certify", run_dir, "--tasks", "10", "--samples", "2", "--all", "--union",
                     "--joint", "--span", "off", "--json", "--cache-dir", "off"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert len(rows) == 2 * len(steps) and all("span_bound" not in r for r in rows)
    assert all(r["statement_of"] == "posterior_bound" for r in rows)
    for name in sorted(os.listdir(os.path.join(run_dir, "certificates"))):
        with open(os.path.join(run_dir, "certificates", name)) as f:
            c = json.load(f)
        if c["union_windows"] == len(steps):
            assert c["delta"] == pytest.approx(TINY_DELTA / (2 * len(steps)))
            assert c["joint_headline_confidence"] == pytest.approx(1 - 2 * TINY_DELTA)
            assert c["joint_confidence"] == pytest.approx(_counted(c, spans=False))
            assert all(x["windows"] == len(steps) for x in c["joint_statements"])
    for bad, msg in ((["--span", "x"], "--span='x' is invalid"),
                     (["--span", "99"], "--span=99 is invalid: allowed 'auto' or distinct")):
        assert cli.main(["certify", run_dir, "--tasks", "10", *bad, "--cache-dir", "off"]) == 2
        assert msg in capsys.readouterr().err
