"""`pblrl run / resume / sweep --distributed` with local CPU processes (127.0.0.1, a free port,
gloo): 7 seeds on 3 processes, padded to 3 lanes each, bit-identical to one process running
its seeds in groups of 3; each process writing its own shards of every checkpoint, which one
process, or three, resume (and a one-process checkpoint resumes on three); a kill -9 of one
process stopping the others within seconds with pblrl's one line, and a three-process resume
bit-identical to the uninterrupted run; bad launches refused with one line each, nothing
written; the coordinator on loopback only. The 10-try kill loop at random moments is
benchmarks/distributed_faults.py."""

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

TINY7 = dict(TINY, seeds=7)
# Metrics that are sums of float products over the seeds' parameters: at another vmapped width
# XLA rounds them differently; everything else is bit for bit at any width.
ROUNDED = ("kl", "bound_sqrt", "bound_klinv")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(tmp_path, env, args, n=3, delay=None, loud=()):
    """`n` processes of `pblrl ARGS --distributed` ([process 0, ...]), --quiet but those in
    `loud`; `delay`: each sleeps that long after writing a metrics chunk."""
    port = _free_port()
    prefix = [sys.executable, "-m", "pblrl_jax.cli"]
    if delay is not None:
        script = tmp_path / "slow_cli.py"
        script.write_text(SLOW_CLI)
        prefix = [sys.executable, str(script), str(delay)]
    procs = [subprocess.Popen(prefix + args + ["--distributed", "--coordinator",
                                               f"127.0.0.1:{port}", "--num-processes", str(n),
                                               "--process-id", str(i)]
                              + ([] if i in loud else ["--quiet"]),
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(n)]
    procs[0].port = port
    return procs


def _wait(procs, timeout=600):
    outs = [p.communicate(timeout=timeout) for p in procs]
    return [p.returncode for p in procs], outs


def _listening(pid: int) -> list:
    """[(address, port)] the TCP sockets of process `pid`'s children listen on (/proc)."""
    kids = [int(d) for d in os.listdir("/proc") if d.isdigit() and _ppid(int(d)) == pid]
    inodes = set()
    for k in kids:
        try:
            for fd in os.listdir(f"/proc/{k}/fd"):
                target = os.readlink(f"/proc/{k}/fd/{fd}")
                if target.startswith("socket:["):
                    inodes.add(target[8:-1])
        except OSError:
            pass
    out = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in open(table).readlines()[1:]:
            f = line.split()
            if f[3] == "0A" and f[9] in inodes:  # LISTEN
                addr, port = f[1].split(":")
                raw = bytes.fromhex(addr)
                words = [raw[i:i + 4][::-1] for i in range(0, len(raw), 4)]
                ip = socket.inet_ntop(socket.AF_INET if len(raw) == 4 else socket.AF_INET6,
                                      b"".join(words))
                out.append((ip, int(port, 16)))
    return out


def _ppid(pid: int):
    try:
        return int(open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[1])
    except (OSError, IndexError, ValueError):
        return None


@pytest.fixture(scope="module")
def setup(env, tmp_path_factory):
    d = tmp_path_factory.mktemp("dist")
    cfg, cfg9 = str(d / "tiny.yaml"), str(d / "tiny9.yaml")
    yaml.safe_dump(TINY7, open(cfg, "w"))
    yaml.safe_dump(dict(TINY7, seeds=9), open(cfg9, "w"))
    three = str(d / "three")
    procs = _launch(d, env, ["run", cfg, "--out", three, "--no-plot"], loud=(0,))
    listening = set()
    while procs[0].poll() is None:  # the coordinator's sockets while the run runs
        listening |= set(_listening(procs[0].pid))
        time.sleep(0.5)
    rcs, outs = _wait(procs)
    assert rcs == [0, 0, 0], outs
    # One process of the same width: 9 seeds in groups of 3 (the 3 processes' padded lanes).
    width3 = str(d / "width3")
    assert cli.main(["run", cfg9, "--out", width3, "--seed-groups", "3", "--quiet",
                     "--no-plot"]) == 0
    return {"d": d, "cfg": cfg, "three": three, "width3": width3, "outs": outs,
            "listening": listening, "port": procs[0].port}


def _rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    assert np.array_equal(np.isnan(a), np.isnan(b))
    return float(np.max(np.abs(a[ok] - b[ok]) / np.maximum(np.abs(b[ok]), 1e-30), initial=0))


def test_seven_seeds_on_three_processes_equal_one_process_of_width_three(setup):
    three, covered = metrics_store.load_metrics(setup["three"])
    width3 = metrics_store.load_metrics(setup["width3"])[0]
    assert covered == TINY7["tasks"] and sorted(three) == sorted(width3)
    assert three["steps"].shape[0] == 7  # gathered whole, the padding lanes dropped
    for k in three:
        assert np.array_equal(three[k], width3[k][:7], equal_nan=True), k
    err = setup["outs"][0][1]
    assert ("7 seeds on 3 processes, 3 lanes each: seeds 0:3, 3:6, 6:7 (process 0, 1, ...); "
            "2 padding lanes repeat seed 6") in err
    assert "[Gloo]" not in err and all(o == ("", "") for o in setup["outs"][1:]), setup["outs"]
    # The coordinator (its rendezvous and JAX's service) listens on loopback only.
    assert setup["port"] in {p for _, p in setup["listening"]}, setup["listening"]
    assert {a for a, _ in setup["listening"]} <= {"127.0.0.1", "::ffff:127.0.0.1"}
    # Process 0 wrote the run directory; each process its own shards of each checkpoint.
    assert rundir.checkpoint_steps(setup["three"]) == [0, 4, 8]
    assert rundir.read_progress(setup["three"])["status"] == "finished"
    ckpts = rundir.RunPaths(setup["three"]).checkpoints
    ck = Checkpointer(ckpts, create=False)
    for step in (4, 8):
        assert {f"ocdbt.process_{i}" for i in range(3)} <= set(
            os.listdir(os.path.join(ckpts, str(step), "state")))
        meta = ck.read_meta(step)
        assert meta["digest"] == "rows" and meta["structure"]["shapes"][0][0] == 9  # padded
    ck.close()


def test_kill_one_of_three_stops_the_others_and_resumes_bit_identically(setup, env):
    """kill -9 of process 0 (it started the coordinator) after its checkpoint at task 4: the
    two others exit within 10 s with one pblrl line each naming it; three processes resume
    bit for bit. The same checkpoint (padded to 9 lanes) resumed by one process: up to the
    rounding of its width 7; that run's own checkpoint (7 rows, one writer) extended on three
    processes again."""
    d, killed = setup["d"], str(setup["d"] / "killed")
    procs = _launch(d, env, ["run", setup["cfg"], "--out", killed, "--no-plot"], delay=1.0)
    t0 = time.time()
    while 4 not in rundir.checkpoint_steps(killed):
        assert time.time() - t0 < 600 and procs[0].poll() is None, procs[0].communicate()
        time.sleep(0.1)
    time.sleep(0.3)
    procs[0].send_signal(signal.SIGKILL)
    t_kill = time.time()
    for p in procs[1:]:
        p.wait(timeout=60)
    took = time.time() - t_kill
    rcs, outs = _wait(procs)
    print(f"survivors out {took:.2f} s after the kill:", [o[1] for o in outs[1:]])
    assert rcs == [-signal.SIGKILL, 4, 4] and took < 10, (rcs, took, outs)
    for out, err in outs[1:]:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and out == "", (out, err)
        assert "process 0 of 3 is lost" in lines[0], lines
        assert f"pblrl resume {killed} --distributed" in lines[0], lines
    assert rundir.read_progress(killed)["tasks_done"] < TINY7["tasks"]
    alone = str(d / "alone")
    shutil.copytree(killed, alone)

    rcs, outs = _wait(_launch(d, env, ["resume", killed, "--no-plot"]))
    assert rcs == [0, 0, 0], outs
    a, b = metrics_store.load_metrics(killed)[0], metrics_store.load_metrics(setup["three"])[0]
    assert all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)  # bit for bit

    assert cli.main(["resume", alone, "--quiet", "--no-plot"]) == 0
    c = metrics_store.load_metrics(alone)[0]
    for k in c:
        assert (_rel(c[k], b[k]) < 1e-4) if k in ROUNDED else np.array_equal(
            c[k], b[k], equal_nan=True), k
    ck = Checkpointer(rundir.RunPaths(alone).checkpoints, create=False)
    assert "digest" not in ck.read_meta(8)  # one process wrote it: 7 rows, whole-bytes digest
    ck.close()
    path = rundir.RunPaths(alone).config
    doc = yaml.safe_load(open(path))
    yaml.safe_dump(dict(doc, tasks=12), open(path, "w"))
    rcs, outs = _wait(_launch(d, env, ["resume", alone, "--no-plot"]))
    assert rcs == [0, 0, 0], outs
    e = metrics_store.load_metrics(alone)[0]
    assert e["steps"].shape == (7, 12)
    assert all(np.array_equal(e[k][:, :8], c[k], equal_nan=True) for k in c)
    ck = Checkpointer(rundir.RunPaths(alone).checkpoints, create=False)
    meta = ck.read_meta(12)
    assert meta["digest"] == "rows" and meta["structure"]["shapes"][0][0] == 9
    ck.close()


def test_a_damaged_shard_is_caught_on_one_process(setup, tmp_path):
    """Bit flips in process 1's shards of the last checkpoint: a one-process restore says the
    checkpoint is corrupted (orbax's read or the rows digest), the one before restores."""
    from pblrl_jax.runs.start import load_checkpoint
    from pblrl_jax.runs.errors import CheckpointError

    run = str(tmp_path / "three")
    shutil.copytree(setup["three"], run)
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
    spec, _, state, done = load_checkpoint(run, step=4)
    assert done == 4 and state.task_index.shape == (7,)  # the padding lanes cut


def _bad_launch(tmp_path, env, tails, timeout=20):
    """Two `pblrl run` processes with their own argument tails: [(rc, seconds, stderr)]."""
    port = _free_port()
    t0 = time.time()
    procs = [subprocess.Popen([sys.executable, "-m", "pblrl_jax.cli", "run", *tail,
                               "--distributed", "--coordinator", f"127.0.0.1:{port}",
                               "--init-timeout", str(timeout), "--quiet", "--no-plot"],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              cwd=tmp_path) for tail in tails]
    out = []
    for p in procs:
        _, err = p.communicate(timeout=timeout + 120)
        out.append((p.returncode, time.time() - t0, err))
    return out


def test_bad_launches_are_one_line_each_and_write_nothing(setup, env, tmp_path):
    cfg = setup["cfg"]
    counts = _bad_launch(tmp_path, env, [
        [cfg, "--out", "b", "--num-processes", "3", "--process-id", "0"],
        [cfg, "--out", "b", "--num-processes", "2", "--process-id", "1"]])
    outdir = _bad_launch(tmp_path, env, [
        [cfg, "--out", "b", "--num-processes", "2", "--process-id", "0"],
        [cfg, "--out", "c", "--num-processes", "2", "--process-id", "1"]])
    print("bad launches (rc, s, stderr):", counts, outdir)
    for results, says in ((counts, "process 1 was given --num-processes 2 and process 0's "
                                   "coordinator 3"),
                          (outdir, "was started differently: --out")):
        for rc, _, err in results:
            assert rc == 2 and err.count("\n") == 1 and says in err, results
    assert not os.path.exists(tmp_path / "b") and not os.path.exists(tmp_path / "c")


@pytest.mark.slow
def test_more_bad_launches(setup, env, tmp_path):
    """No process 0 (a coordinator that never answers), a port in use, an id given twice."""
    cfg = setup["cfg"]
    [(rc, took, err)] = _bad_launch(tmp_path, env, [
        [cfg, "--out", "b", "--num-processes", "2", "--process-id", "1"]], timeout=5)
    assert rc == 2 and "no coordinator answers at 127.0.0.1" in err and err.count("\n") == 1
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        out = subprocess.run([sys.executable, "-m", "pblrl_jax.cli", "run", cfg, "--out", "b",
                              "--distributed", "--coordinator", f"127.0.0.1:{port}",
                              "--num-processes", "2", "--process-id", "0", "--quiet"],
                             env=env, capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert out.returncode == 2 and "cannot listen on 127.0.0.1" in out.stderr, out
    twice = _bad_launch(tmp_path, env, [
        [cfg, "--out", "b", "--num-processes", "3", "--process-id", str(i)] for i in (0, 1, 1)])
    assert all(rc == 2 and "--process-id 1 is given to two processes" in err
               for rc, _, err in twice), twice
    assert not os.path.exists(tmp_path / "b")


@pytest.mark.slow
def test_sweep_on_two_processes_equals_one(setup, env):
    """`pblrl sweep --distributed`: the 2 grid points split over the 2 processes (each runs
    its point, its config cut to it), process 0 writing DIR; returns and costs bit for bit
    against one process, kl and bounds allowed float rounding (one point per process is
    another width than both points in one call; measured: bit for bit too)."""
    d = setup["d"]
    two, one = str(d / "sweep-two"), str(d / "sweep-one")
    args = ["sweep", setup["cfg"], "--grid", "beta=0.01,0.05", "--tasks", "4", "--no-plot"]
    rcs, outs = _wait(_launch(d, env, args + ["--out", two], n=2))
    assert rcs == [0, 0], outs
    assert cli.main(args + ["--out", one, "--quiet"]) == 0
    assert sorted(os.listdir(two)) == sorted(os.listdir(one))
    diffs = {}
    for point in ("beta=0.01", "beta=0.05"):
        a = metrics_store.load_metrics(os.path.join(two, point))[0]
        b = metrics_store.load_metrics(os.path.join(one, point))[0]
        assert sorted(a) == sorted(b) and a["steps"].shape == (TINY7["seeds"], 4)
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
    assert cli.main(["run", "x.yaml", "--peer-timeout", "5"]) == 2
    assert "need --distributed" in capsys.readouterr().err
