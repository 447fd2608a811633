"""The `pblrl` command end to end on a tiny config: run, kill -9 / SIGINT and resume
bit-identically, refusals (changed config, corrupted or missing checkpoint, existing dir),
plot, info, help.

All runs share one persistent JAX compilation cache (in pytest's cache dir), so only the first
compile of a session costs seconds.
"""

import glob
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from pblrl_jax.runs import metrics_store, rundir

from pblrl_jax import cli
from pblrl_jax.commands import info
from pblrl_jax.core.metrics import last_meta

pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")

from conftest import SLOW_CLI, TINY  # noqa: E402



@pytest.fixture(scope="module")
def baseline(env, tiny_yaml, tmp_path_factory):
    """An uninterrupted run of the tiny config (in process)."""
    out = str(tmp_path_factory.mktemp("runs") / "baseline")
    assert cli.main(["run", tiny_yaml, "--out", out, "--quiet"]) == 0
    metrics, covered = metrics_store.load_metrics(out)
    assert covered == TINY["tasks"]
    return out, metrics


def _same(a: dict, b: dict) -> bool:
    assert sorted(a) == sorted(b)
    for k in a:
        nan = np.issubdtype(a[k].dtype, np.floating)
        if a[k].shape != b[k].shape or not np.array_equal(a[k], b[k], equal_nan=nan):
            return False
    return True


def _slow_cli(tmp_path, env, delay, *args):
    script = tmp_path / "slow_cli.py"
    script.write_text(SLOW_CLI)
    return subprocess.Popen([sys.executable, str(script), str(delay), *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_checkpoint(run_dir, step, proc, timeout=120):
    # orbax renames a step directory into place when it is complete.
    t0 = time.time()
    while time.time() - t0 < timeout:
        if step in rundir.checkpoint_steps(run_dir):
            return
        if proc.poll() is not None:
            pytest.fail(f"run ended early: {proc.communicate()}")
        time.sleep(0.05)
    proc.kill()
    pytest.fail("no checkpoint appeared")


def test_sigkill_then_resume_is_bit_identical(env, tiny_yaml, baseline, tmp_path):
    out = str(tmp_path / "killed")
    proc = _slow_cli(tmp_path, env, 0.4, "run", tiny_yaml, "--out", out)
    _wait_for_checkpoint(out, 4, proc)
    time.sleep(0.5)  # let it write metrics past the checkpoint
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    prog = rundir.read_progress(out)
    assert prog["status"] == "running" and prog["tasks_done"] < TINY["tasks"]
    assert "stopped (its process is gone" in info.format_info(out)

    assert cli.main(["resume", out, "--quiet"]) == 0
    metrics, covered = metrics_store.load_metrics(out)
    assert covered == TINY["tasks"]
    assert _same(metrics, baseline[1])
    assert rundir.read_progress(out)["status"] == "finished"
    assert os.path.getsize(os.path.join(out, "summary.json")) > 0
    # Resuming a finished run is a no-op.
    assert cli.main(["resume", out, "--quiet"]) == 0


def test_resume_if_exists_starts_then_continues_after_sigkill(env, tiny_yaml, baseline,
                                                              tmp_path, capsys):
    out = str(tmp_path / "requeued")
    job = ["run", tiny_yaml, "--out", out, "--resume-if-exists", "--no-plot"]
    proc = _slow_cli(tmp_path, env, 0.4, *job)  # nothing there: it starts the run
    _wait_for_checkpoint(out, 4, proc)
    time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    assert rundir.read_progress(out)["tasks_done"] < TINY["tasks"]
    # The requeued job, the same command: continues from the checkpoint, bit-identically.
    assert cli.main(job + ["--quiet"]) == 0
    metrics, covered = metrics_store.load_metrics(out)
    assert covered == TINY["tasks"] and _same(metrics, baseline[1])
    assert rundir.read_progress(out)["sessions"] == 2
    assert cli.main(job) == 0  # finished: a no-op
    assert "already finished" in capsys.readouterr().err
    # Another config there: one line, nothing touched.
    assert cli.main(job + ["--set", "N=4"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds a run of another config: N: 2 (run directory) -> 4" in err[0]
    assert _same(metrics_store.load_metrics(out)[0], baseline[1])
    assert cli.main(job + ["--overwrite"]) == 2


def test_slurm_array_example_is_the_script_and_runs_its_seed_range(tmp_path):
    """docs/RUNNER.md's sbatch block is scripts/slurm_array.sbatch; `bash -n` accepts it, and
    job 1 of the array runs `pblrl run ... --seed-ids 5:10 ... --resume-if-exists` (against a
    stand-in pblrl that records its arguments: no SLURM here)."""
    import re

    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    with open(os.path.join(repo, "docs", "RUNNER.md")) as f:
        doc = f.read()
    block = re.search(r"<!-- slurm-array:begin -->\n```bash\n(.*?)```\n", doc, re.S).group(1)
    script = os.path.join(repo, "scripts", "slurm_array.sbatch")
    with open(script) as f:
        assert f.read() == block
    subprocess.run(["bash", "-n", script], check=True)
    fake = tmp_path / "bin" / "pblrl"
    fake.parent.mkdir()
    fake.write_text('#!/bin/bash\nprintf "%s\\n" "$@" > "$PBLRL_ARGS"\n')
    fake.chmod(0o755)
    env = dict(os.environ, PATH=f"{fake.parent}:{os.environ['PATH']}", SLURM_ARRAY_TASK_ID="1",
               PBLRL_ARGS=str(tmp_path / "args"))
    subprocess.run(["bash", script], check=True, cwd=tmp_path, env=env)
    args = (tmp_path / "args").read_text().split()
    assert args == ["run", "experiments/fig2a.yaml", "--seed-ids", "5:10", "--seed-groups", "1",
                    "--out", "runs/fig2a-jobs/seeds-5-10", "--resume-if-exists", "--quiet"]


def test_sigint_checkpoints_exits_nonzero_and_resumes(env, tiny_yaml, baseline, tmp_path):
    out = str(tmp_path / "interrupted")
    proc = _slow_cli(tmp_path, env, 0.4, "run", tiny_yaml, "--out", out)
    _wait_for_checkpoint(out, 0, proc)
    while not rundir.list_chunks(out):  # the first chunk is done
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGINT, err
    assert "stopped by SIGINT" in err and f"pblrl resume {out}" in err
    prog = rundir.read_progress(out)
    assert prog["status"] == "interrupted"
    assert prog["tasks_done"] < TINY["tasks"]
    assert rundir.checkpoint_steps(out)[-1] == prog["tasks_done"]  # checkpointed on the way out
    assert cli.main(["resume", out, "--quiet"]) == 0
    assert _same(metrics_store.load_metrics(out)[0], baseline[1])


def _copy(baseline, tmp_path, name):
    dst = str(tmp_path / name)
    shutil.copytree(baseline[0], dst)
    return dst


def _edit_config(run_dir, **changes):
    path = os.path.join(run_dir, "config.yaml")
    d = yaml.safe_load(open(path))
    d.update(changes)
    open(path, "w").write(yaml.safe_dump(d))


@pytest.mark.parametrize("changes, key", [({"N": 3}, "N: 2 (checkpoint) -> 3 (config.yaml)"),
                                          ({"alpha": 0.5}, "alpha:"),
                                          ({"seeds": 4}, "seeds: 2 (checkpoint) -> 4")])
def test_changed_config_is_refused(baseline, tmp_path, capsys, changes, key):
    run_dir = _copy(baseline, tmp_path, "changed")
    _edit_config(run_dir, tasks=10, **changes)
    rc = cli.main(["resume", run_dir, "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "differs from the config the checkpoint was made with" in err and key in err
    assert "Traceback" not in err
    # nothing touched (read without the edit check, which refuses this config.yaml)
    assert metrics_store.load_metrics(run_dir, check_config=False)[1] == TINY["tasks"]


def test_extending_tasks_continues_the_same_stream(env, baseline, tmp_path):
    run_dir = _copy(baseline, tmp_path, "extended")
    _edit_config(run_dir, tasks=10)
    assert cli.main(["resume", run_dir, "--quiet"]) == 0
    metrics, covered = metrics_store.load_metrics(run_dir)
    assert covered == 10
    assert _same({k: v[:, :8] for k, v in metrics.items()}, baseline[1])


def test_a_run_dir_from_before_kernels_and_seed_groups_auto_resumes_exactly(env, tiny_yaml,
                                                                           tmp_path):
    """A run made with the old defaults writes a config.yaml without `kernels` and
    `seed_groups` (what every run before those options has): resumed after extending its tasks,
    it continues with the reference kernels and one group, bit-identical to an uninterrupted run
    of the old defaults."""
    old = ["--set", "kernels=reference", "--seed-groups", "1", "--quiet"]
    short, full = str(tmp_path / "short"), str(tmp_path / "full")
    assert cli.main(["run", tiny_yaml, "--out", short, "--tasks", "4", *old]) == 0
    stored = yaml.safe_load(open(os.path.join(short, "config.yaml")))
    assert "kernels" not in stored and "seed_groups" not in stored
    _edit_config(short, tasks=8)
    assert cli.main(["resume", short, "--quiet"]) == 0
    assert cli.main(["run", tiny_yaml, "--out", full, *old]) == 0
    assert _same(metrics_store.load_metrics(short)[0], metrics_store.load_metrics(full)[0])


def test_corrupted_checkpoint_is_reported(baseline, tmp_path, capsys):
    run_dir = _copy(baseline, tmp_path, "corrupt")
    _edit_config(run_dir, tasks=10)
    latest = rundir.checkpoint_steps(run_dir)[-1]
    for f in glob.glob(os.path.join(run_dir, "checkpoints", str(latest), "state", "**", "d", "*"),
                       recursive=True):
        open(f, "wb").write(os.urandom(os.path.getsize(f)))
    rc = cli.main(["resume", run_dir, "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert f"checkpoints/{latest} is corrupted" in err
    assert "--step" in err and "Traceback" not in err


def test_missing_checkpoint_is_reported(baseline, tmp_path, capsys):
    run_dir = _copy(baseline, tmp_path, "nockpt")
    _edit_config(run_dir, tasks=10)
    shutil.rmtree(os.path.join(run_dir, "checkpoints"))
    assert cli.main(["resume", run_dir, "--quiet"]) == 2
    assert "no checkpoint directory" in capsys.readouterr().err


def test_existing_dir_refused_without_overwrite(env, tiny_yaml, baseline, tmp_path, capsys):
    run_dir = _copy(baseline, tmp_path, "existing")
    rc = cli.main(["run", tiny_yaml, "--out", run_dir, "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "already exists" in err and "--overwrite" in err
    assert metrics_store.load_metrics(run_dir)[1] == TINY["tasks"]  # untouched
    other = tmp_path / "not_a_run"
    other.mkdir()
    (other / "precious.txt").write_text("keep me")
    rc = cli.main(["run", tiny_yaml, "--out", str(other), "--overwrite", "--quiet"])
    assert rc == 2 and "not a pblrl run directory" in capsys.readouterr().err
    assert (other / "precious.txt").exists()
    assert cli.main(["run", tiny_yaml, "--out", run_dir, "--overwrite", "--quiet",
                     "--tasks", "4"]) == 0
    assert metrics_store.load_metrics(run_dir)[1] == 4


def test_plot_writes_pngs(baseline, tmp_path, capsys):
    out = str(tmp_path / "fig" / "tiny.png")
    assert cli.main(["plot", baseline[0], "--out", out, "--band", "0.1std", "--ema", "0.9"]) == 0
    for path in (out, str(tmp_path / "fig" / "tiny_bounds.png")):
        with open(path, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"
        assert os.path.getsize(path) > 5000
    # the run itself wrote its plots when it finished
    assert os.path.getsize(os.path.join(baseline[0], "plots", "returns.png")) > 5000
    assert cli.main(["plot", str(tmp_path / "nothing"), "--out", out]) == 2


def test_info(baseline, capsys):
    assert cli.main(["info", baseline[0]]) == 0
    text = capsys.readouterr().out
    assert "status:      finished, 8/8 tasks (100%)" in text
    assert "last meta:   task 8:" in text and "bound_klinv" in text
    assert "N: 2" in text
    assert cli.main(["info", baseline[0], "--json"]) == 0
    assert '"tasks_done": 8' in capsys.readouterr().out


def test_last_meta_of_a_method_without_bound(baseline, tmp_path, capsys):
    """MAML records NaN bounds: progress leaves them out and info says so (no NaN, no warning)."""
    import warnings

    nan = np.full((2, 3), np.nan, np.float32)
    m = {"is_meta": np.array([[False, True, True]] * 2), "window_cost": nan, "kl": nan,
         "bound_sqrt": nan, "bound_klinv": nan}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert last_meta(m, 10) == {"task": 13}
    from pblrl_jax.viz import plotting

    assert not plotting.has_bound(m)  # no empty bounds figure for MAML
    m["kl"] = np.ones((2, 3), np.float32)
    assert plotting.has_bound(m)
    run_dir = str(tmp_path / "maml_like")
    shutil.copytree(baseline[0], run_dir)
    prog_path = os.path.join(run_dir, "progress.json")
    prog = json.load(open(prog_path))
    prog["last_meta"] = {"task": 8}
    json.dump(prog, open(prog_path, "w"))
    assert cli.main(["info", run_dir]) == 0
    assert "last meta:   task 8: no bound" in capsys.readouterr().out


def test_sweep_group_runs_each_point(env, tiny_yaml, tmp_path, capsys):
    out = str(tmp_path / "sweep")
    assert cli.main(["run", tiny_yaml, "--out", out, "--quiet", "--tasks", "4",
                     "--set", "sweep.N=[2,4]"]) == 0
    assert [os.path.relpath(r, out) for r in rundir.find_runs(out)] == ["N=2", "N=4"]
    assert os.path.isfile(os.path.join(out, "experiment.yaml"))
    assert os.path.isfile(os.path.join(out, "plots", "returns.png"))
    assert cli.main(["resume", out, "--quiet"]) == 0  # all finished: nothing to do
    assert cli.main(["info", out]) == 0
    assert capsys.readouterr().out.count("status:      finished") == 2


@pytest.mark.parametrize("command", ["run", "resume", "plot", "info", "merge", "render", "list"])
def test_help(command, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main([command, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "examples:" in out and f"pblrl {command}" in out


def test_run_header_shows_a_task_spec_as_written_and_n_only_where_read():
    from pblrl_jax.runs import experiment_file as yaml_config
    from pblrl_jax.runs.groups import describe

    spec = yaml_config.parse({"env": "gymnax/Pendulum-v1", "method": "single_task",
                              "env_kwargs": {"task": {"m": {"uniform": [0.5, 1.5], "min": 0.1}}}},
                             source="t").runs[0]
    text = describe(spec)
    assert "task={m: {min: 0.1, uniform: [0.5, 1.5]}}" in text or \
        "task={m: {uniform: [0.5, 1.5], min: 0.1}}" in text, text
    assert "((" not in text and " N=" not in text
    assert " N=10," in describe(yaml_config.parse({"method": "pblrl", "N": 10}, source="t").runs[0])


def test_help_states_the_defaults_their_owners_use(capsys):
    """A default the help restates (where argparse does not hold the value) is the one its
    owning module uses: certify's span sample sizes, the run format's kept checkpoints, the
    bench's sizes."""
    from pblrl_jax.analysis import certify
    from pblrl_jax.commands import bench
    from pblrl_jax.runs.runformat import RUN_DEFAULTS

    def help_of(command):
        with pytest.raises(SystemExit):
            cli.main([command, "--help"])
        return " ".join(capsys.readouterr().out.split())

    c = help_of("certify")
    assert f"per span task (default {certify.SPAN_SAMPLES})" in c
    assert f"those thetas (default {certify.SPAN_EPISODES}:" in c
    assert "(default 1000)" in c and "(default 10)" in c  # argparse's own defaults
    assert f"checkpoints kept (default {RUN_DEFAULTS['keep']})" in help_of("run")
    b = help_of("bench")
    seeds = " ".join(map(str, bench.BASE["seeds"]))
    for text in (f"(default {seeds})", f"(default {bench.BASE['tasks']})",
                 f"(default {bench.BASE['env_batch']};", f"(default {bench.BASE['env_steps']})"):
        assert text in b, text
