"""Seed ranges (`pblrl run --seed-ids A:B`) and `pblrl merge`: a 2-job array (seeds 0:2 and
2:4, `--seed-groups 1` each) merged equals the 4-seed run made with `--seed-groups 2` bit for bit
(metrics, identity, checkpoints), reads as one run (info, export) and resumes as one; parts that
do not make one run are refused with one line."""

import os
import shutil

import numpy as np
import pytest
import yaml

from pblrl_jax.runs import metrics_store, rundir

from pblrl_jax import cli
from pblrl_jax.commands import info
from pblrl_jax.runs.start import load_checkpoint

pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")

from conftest import TINY  # noqa: E402

TINY = dict(TINY, seeds=4)
QUIET = ["--quiet", "--no-plot"]


@pytest.fixture(scope="module")
def runs(env, tmp_path_factory):
    """The tiny config's 4-seed run (--seed-groups 2) and its two jobs (0:2 and 2:4)."""
    d = tmp_path_factory.mktemp("merge")
    cfg = str(d / "tiny.yaml")
    with open(cfg, "w") as f:
        yaml.safe_dump(TINY, f)
    out = {"cfg": cfg, "d": d}
    for name, flags in (("full", ["--seed-groups", "2"]),
                        ("job0", ["--seed-ids", "0:2", "--seed-groups", "1"]),
                        ("job1", ["--seed-ids", "2:4", "--seed-groups", "1"])):
        out[name] = str(d / name)
        assert cli.main(["run", cfg, "--out", out[name], *flags, *QUIET]) == 0
    return out


def _same(a: dict, b: dict) -> bool:
    assert sorted(a) == sorted(b)
    return all(a[k].shape == b[k].shape and np.array_equal(
        a[k], b[k], equal_nan=np.issubdtype(a[k].dtype, np.floating)) for k in a)


def test_a_seed_range_holds_the_streams_of_the_bigger_run(runs):
    full = metrics_store.load_metrics(runs["full"])[0]
    job1, covered = metrics_store.load_metrics(runs["job1"])
    assert covered == TINY["tasks"] and job1["steps"].shape[0] == 2
    assert _same({k: v[2:4] for k, v in full.items()}, job1)
    assert rundir.read_config_mapping(runs["job1"])["seed_ids"] == "2:4"
    assert "(ids 2:4)" in info.format_info(runs["job1"])
    assert list(rundir.seed_ids(runs["job1"], 2)) == [2, 3]


def test_merged_jobs_equal_the_single_run(runs, capsys):
    out = str(runs["d"] / "merged")
    assert cli.main(["merge", out, runs["job1"], runs["job0"], *QUIET]) == 0
    merged, covered = metrics_store.load_metrics(out)
    assert covered == TINY["tasks"]
    assert _same(merged, metrics_store.load_metrics(runs["full"])[0])  # bit for bit
    prog = rundir.read_progress(out)
    assert prog["status"] == "finished" and prog["seeds"] == 4
    assert prog["identity_hash"] == rundir.read_progress(runs["full"])["identity_hash"]
    assert [p["seed_ids"] for p in prog["merged_from"]] == ["0:2", "2:4"]
    assert rundir.read_spec(out).seed_groups == 2
    assert rundir.checkpoint_steps(out) == rundir.checkpoint_steps(runs["full"]) == [0, 4, 8]
    # The merged checkpoint is the single run's: same leaves, same config identity.
    _, _, s_merged, done = load_checkpoint(out)
    _, _, s_full, _ = load_checkpoint(runs["full"])
    assert done == TINY["tasks"]
    import jax

    assert all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(
        jax.tree.leaves(s_merged), jax.tree.leaves(s_full)))
    assert "4 seeds, merged from 2 runs" in info.format_info(out)
    assert os.path.isfile(os.path.join(out, rundir.SUMMARY_FILE))


def test_merged_run_resumes_bit_identically(runs):
    d = runs["d"]
    for name, ids in (("short0", "0:2"), ("short1", "2:4")):
        assert cli.main(["run", runs["cfg"], "--out", str(d / name), "--tasks", "4",
                         "--seed-ids", ids, "--seed-groups", "1", *QUIET]) == 0
    out = str(d / "short")
    assert cli.main(["merge", out, str(d / "short0"), str(d / "short1"), *QUIET]) == 0
    cfg = os.path.join(out, rundir.CONFIG_FILE)
    with open(cfg) as f:
        text = f.read().replace("tasks: 4\n", "tasks: 8\n")
    with open(cfg, "w") as f:
        f.write(text)
    assert cli.main(["resume", out, *QUIET]) == 0
    assert _same(metrics_store.load_metrics(out)[0], metrics_store.load_metrics(runs["full"])[0])
    # Tasks done differ: the 4-task job and the 8-task job do not make one run.
    with pytest.raises(Exception, match="has 8 tasks done and .* 4: resume the shorter"):
        from pblrl_jax.commands import merge

        merge.merge(str(d / "x"), [str(d / "short0"), runs["job1"]], quiet=True, plot=False)


def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [x for x in err.strip().splitlines() if x.strip()]
    assert len(lines) == 1, err
    return lines[0]


def test_merge_refusals(runs, capsys):
    d = runs["d"]
    job0, job1 = runs["job0"], runs["job1"]
    # The same seeds twice.
    copy = str(d / "job0-copy")
    shutil.copytree(job0, copy)
    assert cli.main(["merge", str(d / "r1"), job0, copy, *QUIET]) == 2
    assert "seed ranges overlap" in _one_line(capsys)
    # A gap: 0:2 and 4:6.
    gap = str(d / "gap")
    assert cli.main(["run", runs["cfg"], "--out", gap, "--seed-ids", "4:6", "--seed-groups",
                     "1", *QUIET]) == 0
    assert cli.main(["merge", str(d / "r2"), job0, gap, *QUIET]) == 2
    assert "seed ranges leave a gap: " in _one_line(capsys)
    # Another config.
    other = str(d / "other")
    assert cli.main(["run", runs["cfg"], "--out", other, "--seed-ids", "2:4", "--seed-groups",
                     "1", "--set", "beta=0.01", *QUIET]) == 0
    assert cli.main(["merge", str(d / "r3"), job0, other, *QUIET]) == 2
    assert "is not the config of" in (msg := _one_line(capsys)) and "beta: 0.03 -> 0.01" in msg
    # Another vmapped width (2:4 in two groups of 1 against 0:2 in one of 2).
    wide = str(d / "wide")
    assert cli.main(["run", runs["cfg"], "--out", wide, "--seed-ids", "2:4", "--seed-groups",
                     "2", *QUIET]) == 0
    assert cli.main(["merge", str(d / "r4"), job0, wide, *QUIET]) == 2
    assert "seeds per seed group" in _one_line(capsys)
    # OUT is a part; one part only; not a run.
    assert cli.main(["merge", job0, job0, job1, *QUIET]) == 2
    assert "is one of the runs to merge" in _one_line(capsys)
    assert cli.main(["merge", str(d / "r5"), job0, *QUIET]) == 2
    assert "at least two run directories" in _one_line(capsys)
    assert cli.main(["merge", str(d / "r6"), job0, str(d), *QUIET]) == 2
    assert "is not a pblrl run directory" in _one_line(capsys)
    assert not any(os.path.exists(d / f"r{i}") for i in range(1, 7))


def test_groups_merge_run_by_run(runs):
    """The jobs of a method list (group directories) merge into a group; its PB-LRL run is the
    single 4-seed run's, bit for bit."""
    d = runs["d"]
    jobs = []
    for ids in ("2:4", "0:2"):
        jobs.append(str(d / f"group{ids[0]}"))
        assert cli.main(["run", runs["cfg"], "--out", jobs[-1], "--seed-ids", ids,
                         "--seed-groups", "1", "--set", "method=[pblrl,single_task]",
                         *QUIET]) == 0
    out = str(d / "group")
    assert cli.main(["merge", out, *jobs, *QUIET]) == 0
    assert rundir.is_group_dir(out) and rundir.find_runs(out) == [
        os.path.join(out, "pblrl"), os.path.join(out, "single_task")]
    assert _same(metrics_store.load_metrics(os.path.join(out, "pblrl"))[0],
                 metrics_store.load_metrics(runs["full"])[0])
    st = [metrics_store.load_metrics(os.path.join(j, "single_task"))[0] for j in jobs[::-1]]
    assert _same(metrics_store.load_metrics(os.path.join(out, "single_task"))[0],
                 {k: np.concatenate([m[k] for m in st]) for k in st[0]})
    assert cli.main(["resume", out, *QUIET]) == 0  # finished runs: nothing to do
    assert rundir.read_experiment(out).runs[0].seed_groups == 2
    assert cli.main(["merge", str(d / "mixed"), jobs[0], runs["job0"], *QUIET]) == 2
