"""Experiment tracking (`--logger tensorboard csv wandb`): what the loggers write reads back
equal to the run's stored metrics, read with a reader of our own (TFRecord framing + the event
proto) rather than the writer's; a resume logs each task once; wandb works offline."""

import csv
import glob
import os
import struct

import numpy as np
import pytest

from pblrl_jax.runs import metrics_store, rundir, tracking

from pblrl_jax import cli
from pblrl_jax.runs.errors import ConfigError
from pblrl_jax.core.metrics import task_returns

pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")

from conftest import TINY  # noqa: E402


@pytest.fixture(scope="module")
def tracked(env, tiny_yaml, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("runs") / "tracked")
    assert cli.main(["run", tiny_yaml, "--out", out, "--quiet", "--no-plot",
                     "--logger", "tensorboard", "csv"]) == 0
    return out, metrics_store.load_metrics(out)[0]


def read_events(logdir: str) -> dict:
    """{tag: {step: value}} from every event file under `logdir`: TFRecord framing (u64 length,
    u32 crc, payload, u32 crc) parsed here, payloads decoded with the Event proto."""
    from tensorboardX.proto import event_pb2

    out: dict = {}
    for path in sorted(glob.glob(os.path.join(logdir, "**", "events.out.tfevents.*"),
                                 recursive=True)):
        data = open(path, "rb").read()
        i = 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i:i + 8])
            ev = event_pb2.Event.FromString(data[i + 12:i + 12 + n])
            i += 12 + n + 4
            for v in ev.summary.value:
                out.setdefault(v.tag, {})[ev.step] = v.simple_value
    return out


def read_csv(path: str) -> dict:
    out: dict = {}
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["task", "tag", "value"]
    for step, tag, value in rows[1:]:
        assert int(step) not in out.setdefault(tag, {}), f"{tag} at task {step} logged twice"
        out[tag][int(step)] = float(value)
    return out


def expected(m: dict) -> dict:
    """{tag: {step: value}} straight from the stored metrics (means over seeds in float64)."""
    ret = np.asarray(task_returns(m), np.float64)
    out = {}
    for s in range(ret.shape[0]):
        out[f"return/seed_{s}"] = {t + 1: float(ret[s, t]) for t in range(ret.shape[1])}
        out[f"cost/seed_{s}"] = {t + 1: float(m["cost"][s, t]) for t in range(ret.shape[1])}
    out["return/mean"] = {t + 1: float(ret[:, t].mean()) for t in range(ret.shape[1])}
    meta = np.nonzero(m["is_meta"][0])[0]
    out["bound_klinv/mean"] = {t + 1: float(np.mean(np.float64(m["bound_klinv"][:, t])))
                               for t in meta}
    out["kl/seed_1"] = {t + 1: float(m["kl"][1, t]) for t in meta}
    return out


def test_tensorboard_and_csv_read_back_equal_the_metrics(tracked):
    out, m = tracked
    root = rundir.RunPaths(out).tracking
    events = read_events(os.path.join(root, "tensorboard"))
    table = read_csv(os.path.join(root, tracking.CSV_FILE))
    want = expected(m)
    assert len(want["bound_klinv/mean"]) == TINY["tasks"] // TINY["N"]
    for tag, series in want.items():
        assert set(table[tag]) == set(series), tag
        assert set(events[tag]) == set(series), tag
        for step, v in series.items():
            assert table[tag][step] == pytest.approx(v, rel=1e-12, abs=1e-12)  # repr: exact
            assert events[tag][step] == pytest.approx(v, rel=1e-6)  # float32 in the proto
    # Throughput once per chunk, at its last task.
    assert sorted(events["throughput/env_steps_per_s"]) == list(range(2, 9, 2))
    assert rundir.foreign_entries(out) == []  # tracking/ is ours for --overwrite


def test_tracking_leaves_the_metrics_unchanged(env, tracked, tiny_yaml, tmp_path):
    plain = str(tmp_path / "plain")
    assert cli.main(["run", tiny_yaml, "--out", plain, "--quiet", "--no-plot"]) == 0
    m = metrics_store.load_metrics(plain)[0]
    for k, v in tracked[1].items():
        np.testing.assert_array_equal(v, m[k], err_msg=k)


def test_a_resume_from_an_older_checkpoint_logs_each_task_once(env, tracked, tmp_path):
    import shutil

    run_dir = str(tmp_path / "again")
    shutil.copytree(tracked[0], run_dir)
    # From the checkpoint at task 4: tasks 5..8 run again; their rows are replaced, not doubled.
    assert cli.main(["resume", run_dir, "--step", "4", "--quiet", "--no-plot"]) == 0
    table = read_csv(os.path.join(rundir.RunPaths(run_dir).tracking, tracking.CSV_FILE))
    for tag, series in expected(metrics_store.load_metrics(run_dir)[0]).items():
        assert table[tag] == pytest.approx(series, rel=1e-12), tag
    assert rundir.read_spec(run_dir).logger == ("tensorboard", "csv")  # kept in config.yaml


def test_wandb_offline(env, tiny_yaml, tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    out = str(tmp_path / "wb")
    assert cli.main(["run", tiny_yaml, "--out", out, "--quiet", "--no-plot", "--tasks", "4",
                     "--logger", "wandb"]) == 0
    root = rundir.RunPaths(out).tracking
    runs = glob.glob(os.path.join(root, "wandb", "offline-run-*", "run-*.wandb"))
    assert len(runs) == 1 and os.path.getsize(runs[0]) > 0
    run_id = open(os.path.join(root, tracking.WANDB_ID_FILE)).read().strip()
    assert run_id in runs[0]


def test_bad_logger_values_are_one_line_errors(tiny_yaml, capsys):
    for bad, says in (("mlflow", "logger='mlflow' is invalid: allowed one or more of"),):
        assert cli.main(["run", tiny_yaml, "--logger", bad, "--quiet"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and says in err[0], err
    with pytest.raises(ConfigError, match="logger=3 is invalid"):
        tracking.check_loggers(3)
    assert tracking.check_loggers(["csv,tensorboard", "csv"]) == ("csv", "tensorboard")
    assert tracking.check_loggers(None) == ()
