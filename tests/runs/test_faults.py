"""Faults, injected: concurrent writers, kill -9 at start-up, at random moments and after the
final checkpoint, a full disk during a checkpoint and a real one (a small tmpfs or loop image),
non-finite parameters and one diverging seed (on_diverge: stop or continue), `resume --step`
with newer checkpoints, bad files, a kill during the first compile, `--overwrite` beside a
user's files or through a symlink, an unusable compilation cache, runaway sizes, damaged
metrics (flipped, truncated, deleted or stray chunks, with and without the index), plug-in
methods whose step returns a wrongly shaped state or metric, a second SIGTERM. Each ends in a
bit-identical recovery or a clean one-line refusal with the data intact."""

import json
import os
import random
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
from conftest import TINY  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")



# The CLI in a subprocess, with one fault injected (FAULT=kind:arg).
FAULTY_CLI = r"""
import errno, os, signal, sys, time
kind, _, arg = os.environ.get("FAULT", "").partition(":")
import pblrl_jax.runs.rundir as rd
import pblrl_jax.runs.metrics_store as ms
from pblrl_jax.runs.checkpoint import Checkpointer
if kind == "slow":  # sleep after each metrics chunk, so a signal can land mid-run
    _write = ms.write_chunk
    def slow(*a):
        out = _write(*a)
        time.sleep(float(arg))
        return out
    ms.write_chunk = slow
if kind in ("kill_before_first_checkpoint", "enospc_at"):
    _save = Checkpointer.save
    def save(self, step, state, meta):
        if kind == "kill_before_first_checkpoint" and step == 0:
            os.kill(os.getpid(), signal.SIGKILL)
        if kind == "enospc_at" and step == int(arg):
            raise OSError(errno.ENOSPC, "No space left on device")
        return _save(self, step, state, meta)
    Checkpointer.save = save
if kind == "enospc_writing":  # a full disk when summary.json or the plots are written
    import pblrl_jax.viz.plotting as plotting
    def full(path):
        raise OSError(errno.ENOSPC, "No space left on device", path)
    if arg == "summary":
        _json = rd.write_json
        rd.write_json = lambda path, data: (full(path) if path.endswith("summary.json")
                                            else _json(path, data))
    else:
        plotting.plot_dirs = lambda dirs, *a, **k: full(os.path.join(dirs[0], "plots",
                                                                     "returns.png"))
if kind == "kill_at_summary":  # after the final checkpoint, before summary.json
    def die(*a, **k):
        os.kill(os.getpid(), signal.SIGKILL)
    ms.write_summary = die
if kind == "kill_at_init":  # while the first program compiles: before any checkpoint
    import dataclasses
    import pblrl_jax.runs.start as run_start
    _make = run_start.make_trainer
    def make(spec):
        trainer = _make(spec)
        def init(seed_ids):
            import numpy as np
            try:
                np.asarray(seed_ids)  # concrete: the real init (the size check traces it)
            except Exception:
                return trainer.init(seed_ids)
            os.kill(os.getpid(), signal.SIGKILL)
        return dataclasses.replace(trainer, init=init)
    run_start.make_trainer = make
if kind == "nan_seed":  # seed ARG's method state made NaN before the loop runs: it diverges
    import jax, jax.numpy as jnp
    import pblrl_jax.runs.driver as driver
    _run = driver.run_chunks
    def run_chunks(trainer, state, *a, **k):
        poison = lambda x: (x.at[int(arg)].set(jnp.nan)
                            if jnp.issubdtype(x.dtype, jnp.floating) else x)
        return _run(trainer, state.replace(method=jax.tree.map(poison, state.method)), *a, **k)
    driver.run_chunks = run_chunks
from pblrl_jax.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("faults")
    cfg = d / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    script = d / "faulty_cli.py"
    script.write_text(FAULTY_CLI)
    return str(cfg), str(script), d


@pytest.fixture(scope="module")
def baseline(env, files):
    cfg, _, d = files
    out = str(d / "baseline")
    assert cli.main(["run", cfg, "--out", out, "--quiet", "--no-plot"]) == 0
    return metrics_store.load_metrics(out)[0]


def _cli(script, env, fault, *args, wait=True):
    e = dict(env, FAULT=fault)
    p = subprocess.Popen([sys.executable, script, *args], env=e, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    if not wait:
        return p
    out, err = p.communicate(timeout=300)
    return p.returncode, out, err


def _same(a, b):
    assert sorted(a) == sorted(b)
    for k in a:
        nan = np.issubdtype(a[k].dtype, np.floating)
        assert np.array_equal(a[k], b[k], equal_nan=nan), k
    return True


def _one_line(err):
    lines = [x for x in err.strip().splitlines() if x.strip()]
    assert "Traceback" not in err, err
    return lines[-1]


def test_concurrent_writers_are_refused(env, files, baseline):
    cfg, script, d = files
    out = str(d / "locked")
    first = _cli(script, env, "slow:6", "run", cfg, "--out", out, "--no-plot", wait=False)
    t0 = time.time()
    while not rundir.list_chunks(out):  # it is running
        assert first.poll() is None, first.communicate()
        assert time.time() - t0 < 120
        time.sleep(0.05)
    others = [_cli(script, env, "", *args, "--quiet", "--no-plot", wait=False)
              for args in (["run", cfg, "--out", out, "--overwrite"], ["run", cfg, "--out", out],
                           ["resume", out])]
    for p in others:  # all three while the first still runs (4 chunks x 6 s)
        _, err = p.communicate(timeout=300)
        assert p.returncode == 2 and f"is being written by PID {first.pid}" in _one_line(err), err
    assert first.poll() is None  # the refusals came while it ran
    first.communicate(timeout=300)
    assert first.returncode == 0
    assert os.path.isfile(os.path.join(out, "summary.json"))
    assert _same(metrics_store.load_metrics(out)[0], baseline)


def test_kill_before_the_first_checkpoint_resumes_from_task_0(env, files, baseline):
    cfg, script, d = files
    out = str(d / "startup")
    rc, _, _ = _cli(script, env, "kill_before_first_checkpoint", "run", cfg, "--out", out,
                    "--quiet", "--no-plot")
    assert rc == -signal.SIGKILL and rundir.checkpoint_steps(out) == []
    # `run` points to `resume`, and `resume` does it.
    rc, _, err = _cli(script, env, "", "run", cfg, "--out", out, "--quiet")
    assert rc == 2 and f"pblrl resume {out}" in _one_line(err)
    assert cli.main(["resume", out, "--quiet", "--no-plot"]) == 0
    assert _same(metrics_store.load_metrics(out)[0], baseline)


def test_kill_after_the_final_checkpoint_gets_its_summary_from_resume(env, files, baseline):
    cfg, script, d = files
    out = str(d / "final")
    rc, _, _ = _cli(script, env, "kill_at_summary", "run", cfg, "--out", out, "--quiet")
    assert rc == -signal.SIGKILL
    assert rundir.checkpoint_steps(out)[-1] == TINY["tasks"]
    assert not os.path.exists(os.path.join(out, "summary.json"))
    assert cli.main(["resume", out, "--quiet"]) == 0
    assert os.path.isfile(os.path.join(out, "summary.json"))
    assert os.path.isfile(os.path.join(out, "plots", "returns.png"))
    assert _same(metrics_store.load_metrics(out)[0], baseline)


@pytest.mark.parametrize("trial", range(2))
def test_kill_at_a_random_moment_then_resume_is_bit_identical(env, files, baseline, trial):
    cfg, script, d = files
    out = str(d / f"random{trial}")
    p = _cli(script, env, "slow:0.3", "run", cfg, "--out", out, "--quiet", "--no-plot",
             wait=False)
    t0 = time.time()
    while not rundir.checkpoint_steps(out):
        assert p.poll() is None and time.time() - t0 < 120
        time.sleep(0.02)
    time.sleep(random.Random(trial).uniform(0.0, 1.5))
    p.send_signal(signal.SIGKILL)
    p.communicate()
    assert cli.main(["resume", out, "--quiet", "--no-plot"]) == 0
    assert _same(metrics_store.load_metrics(out)[0], baseline)


def test_disk_full_during_a_checkpoint(env, files, baseline):
    cfg, script, d = files
    out = str(d / "enospc")
    rc, _, err = _cli(script, env, "enospc_at:4", "run", cfg, "--out", out, "--quiet",
                      "--no-plot")
    line = _one_line(err)
    assert rc == 2 and "disk full writing the checkpoint at task 4" in line, line
    assert "the latest checkpoint on disk is at task 0" in line, line
    assert rundir.checkpoint_steps(out) == [0]
    assert rundir.read_progress(out)["status"] == "failed: disk full"
    assert cli.main(["resume", out, "--quiet", "--no-plot"]) == 0
    assert _same(metrics_store.load_metrics(out)[0], baseline)


@pytest.mark.parametrize("what, file", [("summary", "summary.json"),
                                         ("plots", "plots/returns.png")])
def test_disk_full_writing_the_summary_or_plots(env, files, baseline, tmp_path, what, file):
    cfg, script, _ = files
    out = str(tmp_path / what)
    rc, _, err = _cli(script, env, f"enospc_writing:{what}", "run", cfg, "--out", out,
                      "--quiet")
    line = _one_line(err)
    assert rc == 2 and f"disk full writing {file}; the run's last checkpoint (task 8) is on " \
                      "disk" in line, err
    assert rundir.read_progress(out)["status"] == "failed: disk full"
    assert cli.main(["resume", out, "--quiet"]) == 0  # writes what is missing
    assert rundir.read_progress(out)["status"] == "finished"
    assert os.path.isfile(os.path.join(out, "summary.json"))
    assert os.path.isfile(os.path.join(out, "plots", "returns.png"))
    assert _same(metrics_store.load_metrics(out)[0], baseline)


def test_divergence_stops_with_the_last_finite_checkpoint(env, files, tmp_path, capsys):
    cfg, _, d = files
    out = str(tmp_path / "diverged")
    rc = cli.main(["run", cfg, "--out", out, "--quiet", "--no-plot", "--set", "alpha=1e6",
                   "beta=1e6"])
    err = capsys.readouterr().err
    assert rc == 3, err
    assert "diverged: seed" in err and "non-finite method." in err, err
    prog = rundir.read_progress(out)
    assert prog["status"] == "diverged" and "diverged" in prog["message"]
    metrics, covered = metrics_store.load_metrics(out)
    assert covered == prog["tasks_done"] < TINY["tasks"]
    # Every seed's metrics up to the stop are kept, the diverged tasks marked by `finite`; the
    # last checkpoint holds finite numbers, so it is before the chunk that diverged.
    first = {int(k): v for k, v in prog["diverged_seeds"].items()}
    for seed, t in first.items():
        assert metrics["finite"][seed, :t].all() and not metrics["finite"][seed, t]
    assert rundir.checkpoint_steps(out)[-1] <= min(first.values()) < covered
    for name in os.listdir(out):  # every JSON file is valid, NaN-free JSON
        if name.endswith(".json"):
            json.loads(open(os.path.join(out, name)).read(),
                       parse_constant=lambda c: pytest.fail(f"{name}: {c}"))


def test_resume_from_an_older_checkpoint_with_newer_ones_present(env, files, baseline,
                                                                 tmp_path, capsys):
    cfg, _, d = files
    out = str(tmp_path / "older")
    shutil.copytree(str(d / "baseline"), out)
    path = os.path.join(out, "config.yaml")
    spec = yaml.safe_load(open(path))
    spec["tasks"] = 12
    open(path, "w").write(yaml.safe_dump(spec))
    assert cli.main(["resume", out, "--step", "4"]) == 0
    err = capsys.readouterr().err
    assert "discarding the checkpoints after task 4" in err
    assert metrics_store.load_metrics(out)[1] == 12
    m = metrics_store.load_metrics(out)[0]
    _same({k: v[:, :8] for k, v in m.items()}, baseline)


@pytest.mark.parametrize("text, message", [
    ("", "the file is empty"),
    ("{}\n", "the file is empty"),
    ("N: 2\nN: 3\n", "duplicate key 'N'"),
    ("env: cartpole-goal\nenv_kwargs: {s: 0.1, s: 0.2}\n", "duplicate key 's'"),
    ("env: cartpole-goal\nenv_kwargs: {s: abc}\n", "s='abc' is invalid"),
    ("env: cartpole-goal\nenv_kwargs: {s: true}\n", "s=True is invalid"),
])
def test_bad_files_are_one_line_errors(tmp_path, capsys, text, message):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    assert cli.main(["run", str(p), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert message in _one_line(err) and "Traceback" not in err


def test_unwritable_out_is_a_one_line_error(files, tmp_path, capsys):
    cfg, _, _ = files
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    assert cli.main(["run", cfg, "--out", str(blocker / "run"), "--quiet"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "cannot create the run directory" in line
    assert cli.main(["plot", str(files[2] / "baseline"), "--out", str(blocker / "x.png")]) == 2
    assert "pblrl: error:" in _one_line(capsys.readouterr().err)


def _tree(root):
    return sorted(os.path.relpath(os.path.join(d, n), root)
                  for d, dirs, names in os.walk(root) for n in dirs + names)


def test_overwrite_never_deletes_a_users_files(files, tmp_path, capsys):
    cfg, _, _ = files
    out = tmp_path / "thesis"
    (out / "photos").mkdir(parents=True)
    (out / "photos" / "a.jpg").write_text("jpg")
    (out / "thesis.tex").write_text("\\begin{document}")
    shutil.copy(cfg, out / "config.yaml")
    rundir.write_progress(str(out), {"status": "finished", "tasks_done": 8, "tasks": 8})
    before = _tree(out)
    for extra in ([], ["--overwrite"]):
        assert cli.main(["run", cfg, "--out", str(out), "--quiet", *extra]) == 2
        line = _one_line(capsys.readouterr().err)
        if extra:
            assert "photos/, thesis.tex" in line and "nothing was deleted" in line, line
        assert _tree(out) == before
    # A foreign file inside a group's run directory makes that run directory foreign.
    group = tmp_path / "group"
    (group / "pblrl" / "metrics").mkdir(parents=True)
    (group / "plots").mkdir()
    (group / "experiment.yaml").write_text("{}\n")
    (group / "pblrl" / "config.yaml").write_text("{}\n")
    (group / "pblrl" / "notes.txt").write_text("mine")
    (group / "maml").mkdir()  # a run killed before it wrote anything
    assert rundir.foreign_entries(str(group)) == ["pblrl/"]
    with pytest.raises(rundir.RunDirError, match="nothing was deleted"):
        rundir.prepare_out(str(group), overwrite=True)
    assert (group / "pblrl" / "notes.txt").exists()
    os.remove(group / "pblrl" / "notes.txt")
    rundir.prepare_out(str(group), overwrite=True)  # only pblrl's: all of it goes
    assert os.listdir(group) == []


def test_overwrite_through_a_symlink(tmp_path):
    target = tmp_path / "target"
    (target / "checkpoints" / "0").mkdir(parents=True)
    (target / "config.yaml").write_text("{}\n")
    rundir.write_progress(str(target), {"status": "finished"})
    (target / ".lock").write_text("")
    (target / "progress.json.tmp123").write_text("")
    link = tmp_path / "link"
    link.symlink_to(target)
    rundir.prepare_out(str(link), overwrite=True)  # followed: the target is emptied
    assert link.is_symlink() and os.listdir(target) == []
    dangling = tmp_path / "dangling"
    dangling.symlink_to(tmp_path / "missing")
    with pytest.raises(rundir.RunDirError, match="is a symlink to .*which does not exist"):
        rundir.prepare_out(str(dangling), overwrite=True)
    # A symlink inside a run directory is the user's: refused, the link and its target kept.
    (target / "config.yaml").write_text("{}\n")
    rundir.write_progress(str(target), {"status": "finished"})
    (target / "data").symlink_to(tmp_path)
    with pytest.raises(rundir.RunDirError, match=r"\(data\)"):
        rundir.prepare_out(str(link), overwrite=True)
    assert (target / "data").is_symlink() and (target / "config.yaml").exists()


def test_unusable_cache_dir_warns_once_and_runs_uncached(env, files, tmp_path):
    cfg, script, _ = files
    blocker = tmp_path / "a_file"
    blocker.write_text("")  # a directory under a file cannot be created, even by root
    e = dict(env, PBLRL_JAX_CACHE=str(blocker / "sub"))
    out = str(tmp_path / "uncached")
    p = subprocess.run([sys.executable, script, "run", cfg, "--out", out, "--no-plot",
                        "--tasks", "2", "--chunk", "2"], env=dict(e, FAULT=""),
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    warnings = [x for x in p.stderr.splitlines() if "compilation cache" in x]
    assert len(warnings) == 1 and "not usable" in warnings[0], p.stderr
    assert "(no persistent cache)" in p.stderr
    assert rundir.read_progress(out)["status"] == "finished"


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0,
                    reason="root ignores directory permissions (the test above covers root)")
def test_read_only_home_warns_and_disables_the_cache(tmp_path, monkeypatch, capsys):
    from pblrl_jax.runs import compilation_cache

    home = tmp_path / "home"
    home.mkdir()
    home.chmod(0o500)
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.delenv(compilation_cache.CACHE_ENV, raising=False)
    try:
        assert compilation_cache.setup() is None
    finally:
        home.chmod(0o700)
    line = _one_line(capsys.readouterr().err)
    assert "pblrl-jax/jax is not usable" in line and "without a persistent cache" in line


def test_kill_during_the_first_compile_leaves_a_resumable_run(env, files, baseline, tmp_path):
    cfg, script, d = files
    out = str(tmp_path / "compile")
    rc, _, _ = _cli(script, env, "kill_at_init", "run", cfg, "--out", out, "--quiet",
                    "--no-plot")
    assert rc == -signal.SIGKILL and not os.path.exists(os.path.join(out, "checkpoints"))
    prog = rundir.read_progress(out)  # written with config.yaml, before compiling
    assert rundir.is_run_dir(out) and prog["status"] == "starting" and prog["tasks_done"] == 0
    rc, _, err = _cli(script, env, "", "run", cfg, "--out", out, "--quiet")
    assert rc == 2 and f"pblrl resume {out}" in _one_line(err)
    # A run directory from before progress.json was written at creation: config.yaml alone.
    old = str(tmp_path / "config_only")
    shutil.copytree(out, old)
    os.remove(os.path.join(old, "progress.json"))
    assert cli.main(["resume", old, "--quiet", "--no-plot"]) == 0
    assert cli.main(["resume", out, "--quiet", "--no-plot"]) == 0
    assert _same(metrics_store.load_metrics(out)[0], baseline)
    assert _same(metrics_store.load_metrics(old)[0], baseline)


@pytest.mark.parametrize("flags, message", [
    (["--tasks", "1000000000000"], "tasks=1000000000000 would write ~"),
    (["--seeds", "100000000"], "seeds=100000000, tasks=8, chunk=2 need ~"),
])
def test_runaway_sizes_are_refused_at_once(files, tmp_path, capsys, flags, message):
    cfg, _, _ = files
    out = tmp_path / "old_run"  # an existing run: a refused --overwrite must not touch it
    out.mkdir()
    shutil.copy(cfg, out / "config.yaml")
    rundir.write_progress(str(out), {"status": "finished", "tasks_done": 8, "tasks": 8})
    before = _tree(out)
    t0 = time.time()
    rc = cli.main(["run", cfg, "--out", str(out), "--overwrite", "--quiet", "--cache-dir", "off",
                   *flags])
    assert time.time() - t0 < 10
    line = _one_line(capsys.readouterr().err)
    assert rc == 2 and message in line and "allowed fewer" in line, line
    assert ("free under" in line) if "write" in message else ("available" in line)
    assert _tree(out) == before


def test_runaway_resume_is_refused(env, files, baseline, tmp_path, capsys):
    _, _, d = files
    out = str(tmp_path / "extended")
    shutil.copytree(str(d / "baseline"), out)
    path = os.path.join(out, "config.yaml")
    spec = yaml.safe_load(open(path))
    spec["tasks"] = 10 ** 12
    open(path, "w").write(yaml.safe_dump(spec))
    before = _tree(out)
    assert cli.main(["resume", out, "--quiet", "--no-plot"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "tasks=1000000000000 would write" in line, line
    assert _tree(out) == before


def test_footprint_admits_the_protocols_and_names_the_limit(monkeypatch):
    from pblrl_jax.runs import footprint, experiment_file as yaml_config
    from pblrl_jax.runs.start import make_trainer
    from pblrl_jax.runs.errors import ConfigError

    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    for name, settings in (("default.yaml", {}), ("fig2a.yaml", {"seeds": 10, "tasks": 2000})):
        exp = yaml_config.load(os.path.join(root, "experiments", name), ("method=pblrl",),
                               settings)
        runs = [(s, make_trainer(s), None) for s in exp.runs]
        footprint.check(runs, "runs/x")  # fits this machine (and any with ~1 GiB free)
        f = footprint.estimate(*runs[0][:2])
        assert f.memory < 1 << 30 and f.disk < 100 << 20, (name, f)
    monkeypatch.setattr(footprint, "available_memory", lambda: 100 << 20)
    with pytest.raises(ConfigError, match=r"of memory .* more than the 100.0 MiB available: "
                                          r"allowed fewer seeds"):
        footprint.check(runs, "runs/x", label="fig2a")


def _damage(run, how):
    """Damages chunk 2-4 (chunk 4-6 for "late") of a copy of the baseline run (8 tasks in
    chunks of 2, checkpoints at 0, 4, 8)."""
    d = os.path.join(run, "metrics")
    chunk = os.path.join(d, "chunk_00000004_00000006.npz" if how == "late"
                         else "chunk_00000002_00000004.npz")
    data = open(chunk, "rb").read()
    if how == "legacy":  # a run from before the index: coverage and readability still checked
        os.remove(os.path.join(d, "index.jsonl"))
    if how in ("flipped", "late"):
        data = data[:300] + bytes([data[300] ^ 0xFF]) + data[301:]
    if how in ("truncated", "legacy"):
        data = data[:len(data) // 2]
    if how == "deleted":
        os.remove(chunk)
    elif how == "stray":  # a copy under a name that overlaps chunk 4-6
        shutil.copy(chunk, os.path.join(d, "chunk_00000002_00000006.npz"))
    else:
        open(chunk, "wb").write(data)


def _snapshot(root):
    return {p: open(os.path.join(root, p), "rb").read() for p in _tree(root)
            if os.path.isfile(os.path.join(root, p))}


@pytest.mark.parametrize("how, says", [
    ("flipped", "chunk_00000002_00000004.npz is damaged (its SHA-256 differs"),
    ("late", "chunk_00000004_00000006.npz is damaged (its SHA-256 differs"),
    ("truncated", "chunk_00000002_00000004.npz is damaged (its SHA-256 differs"),
    ("legacy", "chunk_00000002_00000004.npz is damaged (unreadable: BadZipFile)"),
    ("deleted", "metrics has no chunk for tasks 2-4 (missing before chunk_00000004_00000006"),
    ("stray", "chunk_00000002_00000006.npz was not written by this run"),
])
def test_damaged_metrics_are_refused_by_every_reader_then_repaired(env, files, baseline,
                                                                   tmp_path, capsys, how, says):
    _, _, d = files
    out = str(tmp_path / how)
    shutil.copytree(str(d / "baseline"), out)
    _damage(out, how)
    before = _snapshot(out)
    remedy = "move it out of" if how == "stray" else (
        f"`pblrl resume {out} --repair` recomputes it from the checkpoint at task "
        f"{4 if how == 'late' else 0}")
    for cmd in (["info", out], ["plot", out, "--out", str(tmp_path / "x.png")],
                ["export", out, "--csv", str(tmp_path / "x.csv")],
                ["certify", out, "--tasks", "2", "--samples", "1"],
                ["resume", out, "--quiet", "--no-plot"]):
        assert cli.main(cmd) == 2, cmd
        line = _one_line(capsys.readouterr().err)
        assert says in line and remedy in line, (cmd, line)
    assert _snapshot(out) == before  # no refused command deleted (or changed) anything
    assert not os.path.exists(tmp_path / "x.csv") and not os.path.exists(tmp_path / "x.png")
    assert cli.main(["resume", out, "--repair", "--quiet", "--no-plot"]) == 0
    assert _same(metrics_store.load_metrics(out)[0], baseline)
    assert cli.main(["info", out]) == 0
    assert metrics_store.read_index(out) is not None  # a repaired legacy run has its index


def test_legacy_metrics_without_an_index_still_read(env, files, baseline, tmp_path):
    _, _, d = files
    out = str(tmp_path / "legacy")
    shutil.copytree(str(d / "baseline"), out)
    os.remove(os.path.join(out, "metrics", "index.jsonl"))
    assert metrics_store.read_index(out) is None
    assert _same(metrics_store.load_metrics(out)[0], baseline)
    # A chunk past progress.json's tasks (a kill before it was counted) is not read.
    shutil.copy(os.path.join(out, "metrics", "chunk_00000006_00000008.npz"),
                os.path.join(out, "metrics", "chunk_00000008_00000010.npz"))
    assert metrics_store.load_metrics(out)[1] == TINY["tasks"]


@pytest.fixture
def small_fs(tmp_path):
    """A real, size-limited file system: a 4 MiB tmpfs, else an ext4 loop image; skipped
    where neither can be mounted (not root, or a container without the privilege)."""
    mnt = tmp_path / "small_fs"
    mnt.mkdir()
    attempts = [["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mnt)]]
    image = tmp_path / "small_fs.img"
    attempts.append(["sh", "-c", f"truncate -s 8M {image} && mkfs.ext4 -q {image} && "
                                 f"mount -o loop {image} {mnt}"])
    why = []
    for cmd in attempts:
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode == 0:
            break
        why.append(f"{cmd[0]} {cmd[2] if cmd[0] == 'mount' else 'loop image'}: "
                   f"{(p.stderr.strip() or 'failed').splitlines()[-1]}")
    else:
        pytest.skip("cannot mount a small file system: " + "; ".join(why))
    yield str(mnt)
    subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


@pytest.mark.slow
@pytest.mark.parametrize("leave", [0, 30_000, 150_000])
def test_a_real_full_disk_is_one_true_line_and_resumes_bit_identically(env, files, baseline,
                                                                       small_fs, leave):
    """The run writes into a small file system that a filler file fills (`leave` bytes left)
    once the first checkpoint is on disk: whichever write fails (a metrics chunk, a
    checkpoint, progress.json), the last line names the checkpoint really on disk."""
    cfg, script, _ = files
    out = os.path.join(small_fs, "run")
    p = _cli(script, env, "slow:0.5", "run", cfg, "--out", out, "--quiet", wait=False)
    t0 = time.time()
    while not os.path.isdir(os.path.join(out, "checkpoints", "0")):
        assert p.poll() is None and time.time() - t0 < 120, p.communicate()
        time.sleep(0.02)
    time.sleep(0.2)
    st = os.statvfs(small_fs)
    filler = os.path.join(small_fs, "filler")
    with open(filler, "wb") as f:
        try:
            f.write(b"\0" * max(st.f_bavail * st.f_frsize - leave, 0))
        except OSError:
            pass
    _, err = p.communicate(timeout=300)
    line = _one_line(err)
    assert p.returncode == 2 and "disk full writing " in line, err
    on_disk = sorted(int(n) for n in os.listdir(os.path.join(out, "checkpoints")))
    assert on_disk and f"checkpoint on disk is at task {on_disk[-1]}:" in line, (line, on_disk)
    assert "(progress.json could not be updated)" in line or (
        rundir.read_progress(out)["status"] == "failed: disk full")
    os.remove(filler)
    assert cli.main(["resume", out, "--quiet", "--no-plot"]) == 0
    assert _same(metrics_store.load_metrics(out)[0], baseline)


@pytest.mark.parametrize("on_diverge", ["stop", "continue"])
def test_one_diverging_seed_keeps_the_healthy_seeds_data(env, files, baseline, tmp_path,
                                                         on_diverge):
    """Seed 1's state is made NaN before the first task: `stop` ends the run after the first
    chunk with seed 0's metrics of it kept; `continue` runs seed 0 to the end, bit-identical
    to the baseline's seed 0, and marks seed 1 in progress.json, summary.json and info."""
    cfg, script, _ = files
    out = str(tmp_path / on_diverge)
    rc, _, err = _cli(script, env, "nan_seed:1", "run", cfg, "--out", out, "--quiet",
                      "--no-plot", "--set", f"on_diverge={on_diverge}")
    prog = rundir.read_progress(out)
    assert prog["diverged_seeds"] == {"1": 0}
    metrics, covered = metrics_store.load_metrics(out)
    assert not metrics["finite"][1].any()
    healthy = {k: v[:1] for k, v in baseline.items()}
    if on_diverge == "stop":
        line = _one_line(err)
        assert rc == 3 and "diverged: seed 1, task 0: non-finite method." in line, err
        assert "on_diverge: continue runs the other seeds on" in line
        assert prog["status"] == "diverged" and covered == TINY["chunk"]
        assert _same({k: v[:1] for k, v in metrics.items()},
                     {k: v[:, :covered] for k, v in healthy.items()})
        return
    assert rc == 0 and "Traceback" not in err, err
    assert "warning:" in err and "seed 1, task 0" in err and "marked diverged" in err, err
    assert prog["status"] == "finished" and covered == TINY["tasks"]
    assert _same({k: v[:1] for k, v in metrics.items()}, healthy)
    summary = rundir.read_json(os.path.join(out, "summary.json"))
    assert summary["diverged_seeds"] == {"1": 0} and summary["n_seeds"] == 1
    from pblrl_jax.commands import info

    assert "diverged:    seeds 1 (task 0)" in info.format_info(out)
    # Extended by resume (its state restored NaN for seed 1): the mark is read back.
    path = os.path.join(out, "config.yaml")
    spec = yaml.safe_load(open(path))
    spec["tasks"] = 10
    open(path, "w").write(yaml.safe_dump(spec))
    assert cli.main(["resume", out, "--quiet", "--no-plot"]) == 0
    assert rundir.read_progress(out)["diverged_seeds"] == {"1": 0}
    assert rundir.read_json(os.path.join(out, "summary.json"))["n_seeds"] == 1


BAD_PLUGIN = '''
import jax.numpy as jnp
from pblrl_jax.core.methods import register_method

def init(ctx, cfg, key):
    return {"mu": jnp.zeros(3), "count": jnp.int32(0)}

def bad_state(ctx, state, key, env_params, task_index, cfg):
    return dict(state, mu=jnp.zeros(4)), {"steps": jnp.int32(0), "finetune_returns": jnp.zeros(2)}

def bad_metric(ctx, state, key, env_params, task_index, cfg):
    return state, {"steps": jnp.zeros(2, jnp.int32), "finetune_returns": jnp.zeros(2)}

def no_steps(ctx, state, key, env_params, task_index, cfg):
    return state, {"finetune_returns": jnp.zeros(2)}

for f in (bad_state, bad_metric, no_steps):
    register_method("plugin_" + f.__name__, init, f, overwrite=True)
'''


@pytest.mark.parametrize("method, message", [
    ("plugin_bad_state", "task_step returns state field state['mu'] of shape float32[4], "
                         "expected float32[3] (as init gives it)"),
    ("plugin_bad_metric", "task_step returns metric 'steps' of shape int32[2], expected int32[]"),
    ("plugin_no_steps", "task_step returns no metric 'steps'"),
])
def test_a_plugin_methods_shapes_are_checked_before_the_run(files, tmp_path, capsys, method,
                                                            message, monkeypatch):
    from pblrl_jax.core import methods

    # Registrations are process-global: leave the tables as they were for later modules.
    from pblrl_jax.runs import plugins
    monkeypatch.setattr(methods, "REGISTRY", dict(methods.REGISTRY))
    monkeypatch.setattr(plugins, "_LOADED", dict(plugins._LOADED))
    plugin = tmp_path / f"{method}.py"  # a file per case: a plug-in is imported once
    plugin.write_text(BAD_PLUGIN)
    exp = tmp_path / "plugged.yaml"
    exp.write_text(yaml.safe_dump(dict(TINY, method=method, plugins=[str(plugin)])))
    out = tmp_path / "out"
    assert cli.main(["run", str(exp), "--out", str(out), "--quiet", "--cache-dir", "off"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert f"method={method!r}" in line and message in line, line
    assert not out.exists()  # refused before the run directory is made


def test_the_builtin_methods_pass_the_step_check():
    """The check is skipped for them at run time (its tracing costs ~1 s a run): here it holds."""
    from pblrl_jax.core import methods
    from pblrl_jax.core.config import Config
    from pblrl_jax.core.loop import check_step, make_train

    for name in methods.BUILTIN:
        check_step(make_train(Config(env="cartpole-goal", method=name, horizon=20,
                                     cost_episodes=2, finetune_episodes=2,
                                     episodes_per_update=2)))


def test_an_identity_key_added_later_is_shown_at_its_implied_value():
    from pblrl_jax.runs.runformat import diff_identity

    diffs = diff_identity({"N": 2}, {"N": 2, "kernels": "fused", "seed_groups": 2})
    assert diffs == [("kernels", "reference", "fused"), ("seed_groups", 1, 2)]


def test_export_failures_are_one_line_and_leave_no_temporary(files, baseline, tmp_path, capsys):
    run = str(files[2] / "baseline")
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert cli.main(["export", run, "--csv", str(blocker / "x.csv")]) == 2
    line = _one_line(capsys.readouterr().err)
    assert f"{blocker / 'x.csv'}: cannot write the export" in line and ".tmp" not in line, line
    target = tmp_path / "x.csv"
    target.write_text("")
    target.chmod(0o444)  # root writes it anyway; the temporary must still never remain
    cli.main(["export", run, "--csv", str(target)])
    assert sorted(os.listdir(tmp_path)) == ["a_file", "x.csv"]
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        assert cli.main(["export", run, "--parquet", str(tmp_path / "x.parquet")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "--parquet needs pyarrow: pip install pyarrow" in err


def test_resume_step_on_a_finished_run_and_a_corrupt_summary(env, files, baseline, tmp_path,
                                                             capsys):
    _, _, d = files
    out = str(tmp_path / "finished")
    shutil.copytree(str(d / "baseline"), out)
    open(os.path.join(out, "summary.json"), "w").write('{"n_tasks": 8, "trunc')
    assert cli.main(["resume", out, "--quiet", "--no-plot"]) == 0  # rewrites the summary
    assert metrics_store.read_summary(out)["n_tasks"] == TINY["tasks"]
    assert cli.main(["resume", out, "--step", "4", "--no-plot"]) == 0  # not ignored
    err = capsys.readouterr().err
    assert "resuming from the checkpoint at task 4/8" in err, err
    assert _same(metrics_store.load_metrics(out)[0], baseline)


def test_a_second_sigterm_aborts_with_143_and_says_so(env, files, tmp_path):
    cfg, script, _ = files
    out = str(tmp_path / "aborted")
    p = _cli(script, env, "slow:3", "run", cfg, "--out", out, "--quiet", "--no-plot",
             wait=False)
    t0 = time.time()
    while not rundir.list_chunks(out):
        assert p.poll() is None and time.time() - t0 < 120
        time.sleep(0.05)
    p.send_signal(signal.SIGTERM)
    time.sleep(0.5)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 143 and "aborted by SIGTERM" in _one_line(err), err
    assert rundir.read_progress(out)["status"] == "aborted"


def test_a_sweep_directory_is_pblrls_own(tmp_path):
    group = tmp_path / "sweep"
    group.mkdir()
    (group / "experiment.yaml").write_text("{}\n")
    (group / "sweep.json").write_text("{}\n")
    assert rundir.foreign_entries(str(group)) == []
