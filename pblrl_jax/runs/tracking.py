"""Experiment tracking: a run's scalars, chunk by chunk, to TensorBoard, Weights & Biases or CSV.

`logger: [tensorboard, wandb, csv]` in an experiment file (or `pblrl run/resume --logger ...`)
opens one writer per name for the run; the driver's chunk hook hands each finished chunk's
metrics (already on the host: the jitted loop never waits for a logger) to `Tracker.log_chunk`.
What is logged, with the 1-based task index as the step (`chunk_scalars`):

  return/seed_<s>, return/mean       the task's return (`metrics.task_returns`), per seed and
                                     the mean over seeds
  cost/seed_<s>, cost/mean           the zero-shot cost (the mean cost of the task's cost
                                     episodes, the `cost` metric), where recorded
  <bound>/seed_<s>, <bound>/mean     at meta updates only (is_meta): bound_sqrt, bound_klinv,
                                     window_cost, kl, where recorded
  throughput/env_steps_per_s,        once per chunk, at its last task
  throughput/tasks_per_s

Where they go (inside the run directory, `rundir.TRACKING_DIR`):
  tensorboard   tracking/tensorboard/ (tensorboardX event files; `tensorboard --logdir DIR`
                shows them: the `tensorboard` command is in the track extra)
  csv           tracking/scalars.csv  (columns task, tag, value; one row per scalar)
  wandb         tracking/wandb/       (an optional extra: `pip install -e ".[track]"`); the mode
                is WANDB_MODE's, offline when unset (no network needed; `wandb sync` uploads
                later, WANDB_MODE=online logs live); project WANDB_PROJECT or "pblrl-jax", run
                name the run directory's name, the run's config as wandb's config.

On `pblrl resume` the writers continue at the checkpoint's task: the CSV drops its rows past
it and TensorBoard purges its events past it (tasks redone after a kill are logged once);
wandb resumes the same run id (kept in tracking/wandb_run_id) and ignores steps it has seen.
"""

from __future__ import annotations

import csv
import io
import os
import secrets
from typing import Optional, Sequence

import numpy as np

from pblrl_jax.runs import rundir
from pblrl_jax.runs.errors import ConfigError
# The names are checked where the YAML is read; re-exported for the writers' callers.
from pblrl_jax.runs.experiment_file import LOGGERS, check_loggers  # noqa: F401

BOUND_TAGS = ("bound_sqrt", "bound_klinv", "window_cost", "kl")
CSV_FILE = "scalars.csv"
WANDB_ID_FILE = "wandb_run_id"


def chunk_scalars(start: int, m: dict, stats: Optional[dict] = None) -> list[tuple]:
    """[(step, tag, value)] of one chunk: metrics `m` [S, K] covering tasks start .. start+K-1
    (0-based), `stats` its throughput (`env_steps_per_s`, `tasks_per_s`), see the module doc.
    Pure numpy: the values are the metrics' own float32 values, cast to float."""
    from pblrl_jax.core.metrics import task_returns

    ret = np.asarray(task_returns(m), np.float64)  # [S, K]
    n_seeds, k = ret.shape
    per_task = [("return", ret)]
    if "cost" in m:
        per_task.append(("cost", np.asarray(m["cost"], np.float64).reshape(n_seeds, k, -1)
                         .mean(axis=2)))
    meta = np.asarray(m["is_meta"], bool) if "is_meta" in m else np.zeros((n_seeds, k), bool)
    out = []
    for j in range(k):
        step = start + j + 1
        for tag, v in per_task:
            out += [(step, f"{tag}/seed_{s}", float(v[s, j])) for s in range(n_seeds)]
            out.append((step, f"{tag}/mean", float(v[:, j].mean())))
        who = np.nonzero(meta[:, j])[0]
        if who.size:
            for tag in BOUND_TAGS:
                if tag not in m:
                    continue
                v = np.asarray(m[tag], np.float64)[:, j]
                ok = who[np.isfinite(v[who])]  # MAML's updates record NaN bounds
                if ok.size:
                    out += [(step, f"{tag}/seed_{s}", float(v[s])) for s in ok]
                    out.append((step, f"{tag}/mean", float(v[ok].mean())))
    if stats:
        for key in ("env_steps_per_s", "tasks_per_s"):
            if key in stats:
                out.append((start + k, f"throughput/{key}", float(stats[key])))
    return out


class _Csv:
    def __init__(self, root: str, start: int):
        self.path = os.path.join(root, CSV_FILE)
        rows = []
        if os.path.isfile(self.path):
            with open(self.path, newline="") as f:
                rows = [r for r in csv.reader(f)][1:]
        # Rows past the checkpoint belong to tasks that will be run (and logged) again.
        keep = [r for r in rows if r and int(r[0]) <= start]
        if len(keep) != len(rows) or not rows:
            buf = io.StringIO(newline="")
            w = csv.writer(buf)
            w.writerow(["task", "tag", "value"])
            w.writerows(keep)
            rundir.write_text(self.path, buf.getvalue())
        self.f = open(self.path, "a", newline="")
        self.w = csv.writer(self.f)

    def write(self, scalars: list) -> None:
        self.w.writerows((step, tag, repr(v)) for step, tag, v in scalars)
        self.f.flush()

    def close(self) -> None:
        self.f.close()


class _TensorBoard:
    def __init__(self, root: str, start: int):
        from tensorboardX import SummaryWriter

        # purge_step: events past the checkpoint (from a killed session) are hidden by
        # TensorBoard, so a redone task shows once.
        self.w = SummaryWriter(os.path.join(root, "tensorboard"),
                               purge_step=start + 1 if start > 0 else None)

    def write(self, scalars: list) -> None:
        for step, tag, v in scalars:
            self.w.add_scalar(tag, v, global_step=step)
        self.w.flush()

    def close(self) -> None:
        self.w.close()


class _Wandb:
    def __init__(self, root: str, start: int, name: str, config: dict):
        try:
            import wandb
        except ImportError:
            raise ConfigError('logger=wandb needs the wandb package: pip install -e ".[track]" '
                              "(or pip install wandb)") from None
        id_path = os.path.join(root, WANDB_ID_FILE)
        # Our own id, kept beside the run, so a resume continues the same wandb run.
        run_id = (open(id_path).read().strip() if os.path.isfile(id_path)
                  else secrets.token_hex(4))
        with open(id_path, "w") as f:
            f.write(run_id)
        self.run = wandb.init(project=os.environ.get("WANDB_PROJECT", "pblrl-jax"), name=name,
                              id=run_id, resume="allow", dir=root, config=config,
                              mode=os.environ.get("WANDB_MODE", "offline"))
        self.last = -1

    def write(self, scalars: list) -> None:
        rows: dict = {}
        for step, tag, v in scalars:
            rows.setdefault(step, {})[tag] = v
        for step in sorted(rows):
            if step > self.last:  # wandb's steps only grow: a redone task is logged once
                self.run.log(rows[step], step=step)
                self.last = step

    def close(self) -> None:
        self.run.finish()


class Tracker:
    """The run's writers, opened at task `start` (0 for a fresh run, the checkpoint's on
    resume). `log_chunk` is called from the driver's chunk hook, on the host."""

    def __init__(self, names: Sequence[str], root: str, start: int, name: str = "",
                 config: Optional[dict] = None):
        self.names = tuple(names)
        self.writers = []
        if not self.names:
            return
        os.makedirs(root, exist_ok=True)
        try:
            for n in self.names:
                if n == "csv":
                    self.writers.append(_Csv(root, start))
                elif n == "tensorboard":
                    self.writers.append(_TensorBoard(root, start))
                elif n == "wandb":
                    self.writers.append(_Wandb(root, start, name, config or {}))
                else:
                    raise ConfigError(f"logger={n!r} is invalid: allowed {list(LOGGERS)}")
        except BaseException:
            self.close()
            raise

    def log_chunk(self, start: int, m: dict, stats: Optional[dict] = None) -> None:
        if self.writers:
            scalars = chunk_scalars(start, m, stats)
            for w in self.writers:
                w.write(scalars)

    def close(self) -> None:
        for w in self.writers:
            try:
                w.close()
            except Exception:  # a logger's close never hides the run's own outcome
                pass
        self.writers = []
