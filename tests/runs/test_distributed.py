"""`pblrl run / resume / sweep --distributed` with two local CPU processes (127.0.0.1, a free
port, gloo): the seeds (or sweep points) sharded over both processes' devices, process 0
writing the run directory and each process its own shards of every checkpoint; metrics equal
to a one-process run up to float rounding, and a kill -9 of process 0 followed by a
two-process resume bit-identical to the uninterrupted two-process run."""

import os
import shutil
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from pblrl_jax.runs import metrics_store, rundir

from pblrl_jax import cli
from pblrl_jax.runs.checkpoint import Checkpointer

pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")

from conftest import SLOW_CLI, TINY  # noqa: E402

TINY = dict(TINY, seeds=4)
# Metrics that are sums of float products over the seeds' parameters: XLA compiles the sharded
# program differently, so these move by float rounding; everything else is bit for bit.
ROUNDED = ("kl", "bound_sqrt", "bound_klinv")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(tmp_path, env, args, delay=None):
    """Two processes of `pblrl ARGS --distributed`; [process 0, process 1]."""
    port = _free_port()
    prefix = [sys.executable, "-m", "pblrl_jax.cli"]
    if delay is not None:
        script = tmp_path / "slow_cli.py"
        script.write_text(SLOW_CLI)
        prefix = [sys.executable, str(script), str(delay)]
    return [subprocess.Popen(prefix + args + ["--distributed", "--coordinator",
                                              f"127.0.0.1:{port}", "--num-processes", "2",
                                              "--process-id", str(i)],
                             env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for i in (0, 1)]


def _wait(procs, timeout=400):
    outs = [p.communicate(timeout=timeout) for p in procs]
    return [p.returncode for p in procs], outs


@pytest.fixture(scope="module")
def setup(env, tmp_path_factory):
    d = tmp_path_factory.mktemp("dist")
    cfg = str(d / "tiny.yaml")
    with open(cfg, "w") as f:
        yaml.safe_dump(TINY, f)
    two = str(d / "two")
    rcs, outs = _wait(_launch(d, env, ["run", cfg, "--out", two, "--quiet", "--no-plot"]))
    assert rcs == [0, 0], outs
    one = str(d / "one")
    assert cli.main(["run", cfg, "--out", one, "--seed-groups", "1", "--quiet",
                     "--no-plot"]) == 0
    return {"d": d, "cfg": cfg, "two": two, "one": one}


def _rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    assert np.array_equal(np.isnan(a), np.isnan(b))
    return float(np.max(np.abs(a[ok] - b[ok]) / np.maximum(np.abs(b[ok]), 1e-30), initial=0))


def test_two_processes_equal_one_up_to_rounding(setup):
    two, covered = metrics_store.load_metrics(setup["two"])
    one = metrics_store.load_metrics(setup["one"])[0]
    assert covered == TINY["tasks"] and sorted(two) == sorted(one)
    assert two["steps"].shape[0] == TINY["seeds"]  # gathered whole, not per process
    diffs = {k: _rel(two[k], one[k]) for k in two}
    print("largest relative difference per metric:", diffs)
    for k in two:
        if k in ROUNDED:
            assert diffs[k] < 1e-4, (k, diffs[k])
        else:
            assert np.array_equal(two[k], one[k], equal_nan=True), k
    # Process 0 wrote the run directory: one config, checkpoints, a finished progress.
    assert rundir.checkpoint_steps(setup["two"]) == [0, 4, 8]
    assert rundir.read_progress(setup["two"])["status"] == "finished"
    # ... and each process its own shards of each checkpoint (orbax's multi-process save).
    ckpts = rundir.RunPaths(setup["two"]).checkpoints
    for step in (0, 4, 8):
        assert {"ocdbt.process_0", "ocdbt.process_1"} <= set(
            os.listdir(os.path.join(ckpts, str(step), "state")))
    ck = Checkpointer(ckpts, create=False)
    assert ck.read_meta(8)["digest"] == "rows"
    ck.close()


def test_kill_then_two_process_resume_is_bit_identical(setup, env, capsys):
    d, killed = setup["d"], str(setup["d"] / "killed")
    procs = _launch(d, env, ["run", setup["cfg"], "--out", killed, "--quiet", "--no-plot"],
                    delay=1.0)
    t0 = time.time()
    while 4 not in rundir.checkpoint_steps(killed):
        assert time.time() - t0 < 400 and procs[0].poll() is None, procs[0].communicate()
        time.sleep(0.1)
    time.sleep(0.3)
    procs[0].send_signal(signal.SIGKILL)
    t_kill = time.time()
    rcs, outs = _wait(procs, timeout=120)
    assert rcs[0] == -signal.SIGKILL and rcs[1] != 0
    assert time.time() - t_kill < 120  # process 1 does not hang
    # Process 0 hosts JAX's coordination service: with it gone, JAX's client in process 1
    # may abort the process (its own message, a stack trace after it) before the failed
    # collective reaches pblrl's one line; which comes first is a race (docs/RUNNER.md).
    assert ("another process of the distributed run failed or died" in outs[1][1]
            or "another task died" in outs[1][1]), outs[1][1][-2000:]
    assert rundir.read_progress(killed)["tasks_done"] < TINY["tasks"]
    alone = str(d / "alone")
    shutil.copytree(killed, alone)

    rcs, outs = _wait(_launch(d, env, ["resume", killed, "--quiet", "--no-plot"]))
    assert rcs == [0, 0], outs
    a, b = metrics_store.load_metrics(killed)[0], metrics_store.load_metrics(setup["two"])[0]
    assert all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)  # bit for bit

    # The same checkpoint resumed by one process: equal up to the same rounding.
    assert cli.main(["resume", alone, "--quiet", "--no-plot"]) == 0
    c = metrics_store.load_metrics(alone)[0]
    for k in c:
        assert (_rel(c[k], b[k]) < 1e-4) if k in ROUNDED else np.array_equal(
            c[k], b[k], equal_nan=True), k


def test_a_damaged_shard_is_caught_on_one_process(setup, tmp_path):
    """Bit flips in process 1's shards of the last checkpoint: a one-process restore says the
    checkpoint is corrupted (orbax's read or the rows digest), the one before restores."""
    from pblrl_jax.runs.start import load_checkpoint
    from pblrl_jax.runs.errors import CheckpointError

    run = str(tmp_path / "two")
    shutil.copytree(setup["two"], run)
    state_dir = os.path.join(rundir.RunPaths(run).checkpoints, "8", "state", "ocdbt.process_1")
    files = [os.path.join(r, f) for r, _, fs in os.walk(state_dir) for f in fs
             if os.sep + "d" in r]
    assert files
    for f in files:
        data = bytearray(open(f, "rb").read())
        mid = len(data) // 2
        data[mid:mid + 4] = bytes(b ^ 0xFF for b in data[mid:mid + 4])
        open(f, "wb").write(bytes(data))
    with pytest.raises(CheckpointError, match=r"/8 is corrupted"):
        load_checkpoint(run)
    assert load_checkpoint(run, step=4)[3] == 4


def test_two_process_resume_of_a_one_process_checkpoint(setup, env):
    """A checkpoint one process wrote (whole-bytes digest) restores on two processes (each
    reads it whole, then keeps its shards); --step 4 discards the later checkpoint."""
    d, again = setup["d"], str(setup["d"] / "one-again")
    shutil.copytree(setup["one"], again)
    rcs, outs = _wait(_launch(d, env, ["resume", again, "--step", "4", "--quiet",
                                       "--no-plot"]))
    assert rcs == [0, 0], outs
    a, b = metrics_store.load_metrics(again)[0], metrics_store.load_metrics(setup["one"])[0]
    for k in a:
        assert (_rel(a[k], b[k]) < 1e-4) if k in ROUNDED else np.array_equal(
            a[k], b[k], equal_nan=True), k
    ck = Checkpointer(rundir.RunPaths(again).checkpoints, create=False)
    assert ck.steps() == [0, 4, 8] and ck.read_meta(8)["digest"] == "rows"  # 8 made anew
    assert "digest" not in ck.read_meta(4)  # the one-process save, as it was
    ck.close()


@pytest.mark.slow
def test_sweep_on_two_processes_equals_one(setup, env):
    """`pblrl sweep --distributed`: the 2 grid points sharded over the 2 processes, process 0
    writing DIR; returns and costs bit for bit against one process, kl and bounds rounded."""
    d = setup["d"]
    two, one = str(d / "sweep-two"), str(d / "sweep-one")
    args = ["sweep", setup["cfg"], "--grid", "beta=0.01,0.05", "--tasks", "4", "--quiet",
            "--no-plot"]
    rcs, outs = _wait(_launch(d, env, args + ["--out", two]))
    assert rcs == [0, 0], outs
    assert cli.main(args + ["--out", one]) == 0
    assert sorted(os.listdir(two)) == sorted(os.listdir(one))
    diffs = {}
    for point in ("beta=0.01", "beta=0.05"):
        a = metrics_store.load_metrics(os.path.join(two, point))[0]
        b = metrics_store.load_metrics(os.path.join(one, point))[0]
        assert sorted(a) == sorted(b) and a["steps"].shape == (TINY["seeds"], 4)
        for k in a:
            diffs[k] = max(diffs.get(k, 0.0), _rel(a[k], b[k]))
            if k not in ROUNDED:
                assert np.array_equal(a[k], b[k], equal_nan=True), (point, k)
    print("sweep: largest relative difference per metric:", diffs)
    assert all(diffs[k] < 1e-4 for k in ROUNDED if k in diffs), diffs


def test_distributed_flags_need_distributed(capsys):
    for command in ("run", "sweep"):
        assert cli.main([command, "x.yaml", "--process-id", "1"]) == 2
        assert "need --distributed" in capsys.readouterr().err
