"""The run directory: its layout and files, read and written here alone (the metrics chunks and
summary.json through `metrics_store`, checkpoints through `checkpoint`).

A run directory holds:

    config.yaml                  the resolved run (every Config field + seeds, tasks, chunk,
                                 checkpoint_every, keep); `pblrl resume` reads it back
    progress.json                status, tasks done, timings, latest metrics (rewritten atomically)
    metrics/chunk_AAAAAAAA_BBBBBBBB.npz
                                 metrics of tasks [A, B) (arrays [S, B-A, ...], see
                                 metrics.METRIC_DOCS), one file per chunk, written atomically
    metrics/index.jsonl          the SHA-256 of each chunk as written (one JSON line per chunk);
                                 every reader checks the chunks against it and for coverage
    checkpoints/<tasks_done>/    orbax checkpoints (checkpoint.py), the last `keep` kept
    summary.json                 metrics.summarize() of the whole run (when it stops)
    certificate.json, certificates/<tasks>.json
                                 `pblrl certify`'s output (the latest call; one per checkpoint)
    plots/returns.png, plots/returns_bounds.png

A method list or a sweep makes a group directory: experiment.yaml (the experiment after
overrides) and one run directory per grid point (DIR/<method>/N=25, ...). `pblrl run`, `resume`,
`sweep`, `certify`, `info`, `plot` and the Python API's `experiment.save` all go through here, so
what one writes the others read. JSON files never hold NaN or Infinity: they are written as null.
"""

from __future__ import annotations

import dataclasses
import glob
import json
import math
import os
import shutil
import socket
from typing import Optional

import numpy as np

from pblrl_jax.runs import runformat, experiment_file as yaml_config
from pblrl_jax.runs.errors import RunDirError
from pblrl_jax.runs.runformat import write_text

LOCK_FILE = ".lock"
CONFIG_FILE = "config.yaml"
PROGRESS_FILE = "progress.json"
SUMMARY_FILE = "summary.json"
EXPERIMENT_FILE = "experiment.yaml"
SWEEP_FILE = "sweep.json"  # `pblrl sweep`'s record of its points and timings
CERTIFICATE_FILE = "certificate.json"
CERTIFICATES_DIR = "certificates"
METRICS_DIR = "metrics"
CHECKPOINT_DIR = "checkpoints"
PLOTS_DIR = "plots"
TRACKING_DIR = "tracking"  # the loggers' files (tracking.py): event files, scalars.csv, wandb
_NOT_RUNS = (METRICS_DIR, CHECKPOINT_DIR, PLOTS_DIR, CERTIFICATES_DIR)


@dataclasses.dataclass(frozen=True)
class RunPaths:
    root: str

    @property
    def config(self) -> str:
        return os.path.join(self.root, CONFIG_FILE)

    @property
    def summary(self) -> str:
        return os.path.join(self.root, SUMMARY_FILE)

    @property
    def checkpoints(self) -> str:
        return os.path.join(self.root, CHECKPOINT_DIR)

    @property
    def tracking(self) -> str:
        """tracking/: what the run's loggers write (`tracking.py`)."""
        return os.path.join(self.root, TRACKING_DIR)

    @property
    def returns_plot(self) -> str:
        """plots/returns.png (its bounds figure beside it, returns_bounds.png)."""
        return os.path.join(self.root, PLOTS_DIR, "returns.png")


# ----------------------------------------------------------------------------------------------
# Finding runs


def is_run_dir(path: str) -> bool:
    return os.path.isfile(os.path.join(path, CONFIG_FILE)) and (
        os.path.isfile(os.path.join(path, PROGRESS_FILE)))


def never_started(path: str) -> bool:
    """Whether `path` holds the config.yaml of a run killed before it wrote progress.json (as
    runs made before progress.json was written with it could be): no progress.json, no
    checkpoint, no metrics. `pblrl resume` starts such a run at task 0."""
    return (os.path.isfile(os.path.join(path, CONFIG_FILE))
            and not os.path.exists(os.path.join(path, PROGRESS_FILE))
            and not checkpoint_steps(path) and not list_chunks(path))


def is_group_dir(path: str) -> bool:
    return os.path.isfile(os.path.join(path, EXPERIMENT_FILE))


def find_runs(path: str) -> list[str]:
    """The run directories at or below `path` (sorted); [] when there are none."""
    if is_run_dir(path):
        return [path]
    out = []
    if os.path.isdir(path):
        for name in sorted(os.listdir(path)):
            sub = os.path.join(path, name)
            if os.path.isdir(sub) and name not in _NOT_RUNS:
                out.extend(find_runs(sub))
    return out


def default_out(config_path: str) -> str:
    return os.path.join("runs", os.path.splitext(os.path.basename(config_path))[0])


class RunLock:
    """An exclusive lock on a run (or group) directory, held by the one process that writes it.

    `flock` on DIR/.lock, which the kernel releases when the holder dies (kill -9 included), so a
    stale lock is taken over by the next writer with no clean-up. The file records the holder's
    PID and host for the message a second writer gets.
    """

    def __init__(self, directory: str):
        self.path = os.path.join(directory, LOCK_FILE)
        self._fd: Optional[int] = None

    def acquire(self) -> "RunLock":
        import fcntl

        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.read(fd, 200).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise RunDirError(f"{os.path.dirname(self.path)} is being written by {holder}; "
                              "wait for it or stop it (Ctrl-C checkpoints) first") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"PID {os.getpid()} on {socket.gethostname()}\n".encode())
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing releases the flock
            self._fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()
        return False


def is_locked(directory: str) -> bool:
    """Whether a live process holds `directory`'s lock."""
    if not os.path.isfile(os.path.join(directory, LOCK_FILE)):
        return False
    try:
        RunLock(directory).acquire().release()
        return False
    except RunDirError:
        return True


def check_unlocked(directory: str) -> None:
    """Raises the holder's message if a live process writes `directory` (or a run below it)."""
    for d in [directory] + (find_runs(directory) if os.path.isdir(directory) else []):
        if os.path.isdir(d) and os.path.isfile(os.path.join(d, LOCK_FILE)):
            RunLock(d).acquire().release()


# What pblrl writes in a run or group directory, by name: `--overwrite` removes these and nothing
# else. Files may also appear as their atomic-write temporaries, NAME.tmp<pid>.
OWN_FILES = (CONFIG_FILE, PROGRESS_FILE, SUMMARY_FILE, CERTIFICATE_FILE, EXPERIMENT_FILE,
             SWEEP_FILE, LOCK_FILE)
OWN_DIRS = (METRICS_DIR, CHECKPOINT_DIR, PLOTS_DIR, CERTIFICATES_DIR, TRACKING_DIR)


def _own_file(name: str) -> bool:
    base, tmp, pid = name.partition(".tmp")
    return base in OWN_FILES and (not tmp or pid.isdigit())


def foreign_entries(path: str) -> list[str]:
    """The names in directory `path` that pblrl did not write (sorted; a folder as `name/`).

    Ours: the files and folders named in OWN_FILES and OWN_DIRS (a folder whole, with what is
    in it), and, in a group directory, the folders of its runs: any folder holding only such
    entries (DIR/pblrl/N=25/...), or empty. A symlink is never ours (pblrl writes none), nor a
    file where pblrl writes a folder or the reverse.
    """
    group = os.path.isfile(os.path.join(path, EXPERIMENT_FILE))
    out = []
    for name in sorted(os.listdir(path)):
        full = os.path.join(path, name)
        if os.path.islink(full):
            out.append(name)
        elif os.path.isdir(full):
            if name in OWN_DIRS:
                continue
            inside = os.listdir(full)
            if (inside or not group) and (not inside or foreign_entries(full)):
                out.append(name + "/")
        elif not _own_file(name):
            out.append(name)
    return out


def _names(names: list[str], most: int = 4) -> str:
    return ", ".join(names[:most]) + (f" and {len(names) - most} more" if len(names) > most
                                      else "")


def prepare_out(out: str, overwrite: bool) -> None:
    """Makes `out` ready for a new run or group.

    A directory holding nothing, or only a `.lock` (a run killed before it wrote anything), is
    used as it is. Any other non-empty one is refused unless `overwrite`; then only pblrl's own
    entries (`foreign_entries`) are removed, and only when there is nothing else: a directory
    with anything else in it is refused whole, before anything is deleted, and so is one a live
    process writes. A symlink to a directory is followed: its target is emptied and used.
    """
    if os.path.islink(out) and not os.path.exists(out):
        raise RunDirError(f"{out} is a symlink to {os.readlink(out)}, which does not exist; "
                          "create the target or give another --out")
    if os.path.exists(out) and not os.path.isdir(out):
        raise RunDirError(f"{out} exists and is not a directory")
    entries = os.listdir(out) if os.path.isdir(out) else []
    if entries and set(entries) != {LOCK_FILE}:
        foreign = foreign_entries(out)
        ours = is_run_dir(out) or is_group_dir(out) or never_started(out)
        if ours:  # a live writer's message comes first, whatever else is asked
            check_unlocked(out)
        if not ours and foreign:
            raise RunDirError(f"{out} is not empty and is not a pblrl run directory (it holds "
                              f"{_names(foreign)}); nothing was deleted: give another --out")
        if not overwrite:
            what = ""
            if is_run_dir(out):
                p = read_progress(out)
                status = p.get("status")
                if status in ("running", "starting"):
                    status = "stopped (its process is gone)"
                what = f" (a {status} run, {p.get('tasks_done')}/{p.get('tasks')} tasks)"
            elif is_group_dir(out):
                what = f" (a group of {len(find_runs(out))} runs)"
            elif never_started(out):
                what = " (a run stopped before its first task, 0 tasks)"
            elif not foreign:
                what = " (pblrl's files of a run that never started)"
            hint = f", or `pblrl resume {out}` to continue it" if ours else ""
            raise RunDirError(f"{out} already exists{what}; pass --overwrite to replace it{hint}")
        if foreign:
            raise RunDirError(f"{out} holds files pblrl did not write ({_names(foreign)}); "
                              "--overwrite removes only a run's own files, so nothing was "
                              "deleted: move them out or give another --out")
        check_unlocked(out)
        for name in entries:
            full = os.path.join(out, name)
            if os.path.isdir(full):
                shutil.rmtree(full)
            else:
                os.remove(full)
    elif entries:
        check_unlocked(out)
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as e:
        raise RunDirError(f"{out}: cannot create the run directory: {e.strerror}") from None
    if not os.access(out, os.W_OK):
        raise RunDirError(f"{out}: the run directory is not writable")


# ----------------------------------------------------------------------------------------------
# Atomic JSON (no NaN: null)


def _finite(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def _json_default(x):
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.floating):
        return float(x)
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


def to_json(data) -> str:
    """JSON text of `data` with NaN and +-Infinity written as null (valid JSON for every
    parser)."""
    plain = json.loads(json.dumps(data, default=_json_default))
    return json.dumps(_finite(plain), indent=2, allow_nan=False)


def write_json(path: str, data) -> None:
    write_text(path, to_json(data) + "\n")


def _rewrite_in_place(path: str, text: str) -> bool:
    """Overwrites `path` in the blocks it already holds, when `text` fits in them: on a full
    disk a new file cannot be written, but these blocks can. Not atomic (a kill in the middle
    would tear it), so only a last resort. Returns whether it was done."""
    try:
        if len(text.encode()) > os.stat(path).st_blocks * 512:
            return False
        with open(path, "r+") as f:
            f.write(text)
            f.truncate()
            f.flush()
            os.fsync(f.fileno())
        return True
    except OSError:
        return False


def read_json(path: str):
    with open(path) as f:
        return json.load(f)


# ----------------------------------------------------------------------------------------------
# config.yaml, experiment.yaml, progress.json


def write_config(run_dir: str, spec: "runformat.RunSpec", header: str) -> None:
    runformat.dump_yaml(spec.to_dict(), os.path.join(run_dir, CONFIG_FILE), header=header)


def read_spec(run_dir: str) -> "runformat.RunSpec":
    return yaml_config.load_run_spec(os.path.join(run_dir, CONFIG_FILE), stored=True)


def read_config_mapping(run_dir: str) -> dict:
    return yaml_config.read_yaml(os.path.join(run_dir, CONFIG_FILE))


def seed_ids(run_dir: str, n_seeds: int) -> np.ndarray:
    """i64[S]: the seed ids of a run's S metric rows: config.yaml's `seed_ids: A:B` (A..B-1),
    else 0..S-1."""
    try:
        rng = runformat.seed_range_value(read_config_mapping(run_dir).get("seed_ids"))
    except Exception:  # no readable config.yaml: rows are seeds 0..S-1
        rng = None
    if rng is None or rng[1] - rng[0] != n_seeds:
        return np.arange(n_seeds)
    return np.arange(rng[0], rng[1])


def write_experiment(group_dir: str, doc: dict, header: str) -> None:
    runformat.dump_yaml(runformat.for_storage(doc), os.path.join(group_dir, EXPERIMENT_FILE),
                        header=header)


def read_experiment(group_dir: str) -> "yaml_config.Experiment":
    path = os.path.join(group_dir, EXPERIMENT_FILE)
    return yaml_config.parse(runformat.stored_mapping(yaml_config.read_yaml(path)), source=path)


def read_progress(run_dir: str) -> dict:
    try:
        return read_json(os.path.join(run_dir, PROGRESS_FILE))
    except (OSError, ValueError) as e:
        raise RunDirError(f"{run_dir}: cannot read {PROGRESS_FILE}: {e}") from None


def write_progress(run_dir: str, progress: dict) -> None:
    """progress.json, atomically; on a full disk, in the blocks the old one holds if it fits
    (so that a run stopped by a full disk can still say so)."""
    import errno

    path = os.path.join(run_dir, PROGRESS_FILE)
    try:
        write_json(path, progress)
    except OSError as e:
        if e.errno != errno.ENOSPC or not _rewrite_in_place(path, to_json(progress) + "\n"):
            raise


def recorded_identity(run_dir: str) -> tuple[Optional[dict], Optional[str], str]:
    """(identity, identity hash, where) recorded when the run was written: the latest
    checkpoint's meta (its identity mapping and hash, read as the JSON orbax wrote), else
    progress.json's hash (sweep points, API saves: no mapping). (None, None, "") when neither
    says."""
    for step in reversed(checkpoint_steps(run_dir)):
        try:
            meta = read_json(os.path.join(run_dir, CHECKPOINT_DIR, str(step), "meta",
                                          "metadata"))
        except (OSError, ValueError):
            continue
        if isinstance(meta, dict) and meta.get("identity_hash"):
            return meta.get("identity"), meta["identity_hash"], "checkpoint"
    try:
        recorded = read_progress(run_dir).get("identity_hash")
    except RunDirError:
        recorded = None
    return None, recorded, "progress.json"


def config_edited(run_dir: str) -> Optional[str]:
    """One line when config.yaml no longer describes the run that was written (edited by hand
    after it was made: a key that changes results differs from the identity recorded in its
    checkpoint, or progress.json), naming the keys where the checkpoint says; None when it
    describes it, or when nothing recorded can tell."""
    try:
        spec = read_spec(run_dir)
    except Exception:  # an unreadable config.yaml is its readers' own error
        return None
    identity, recorded, where = recorded_identity(run_dir)
    now = spec.identity()
    if not recorded or recorded == runformat.identity_hash(now):
        return None
    diffs = runformat.diff_identity(identity, now) if identity else []
    what = "; ".join(f"{k}: {a!r} ({where}) -> {b!r} ({CONFIG_FILE})" for k, a, b in diffs)
    return (f"{run_dir}/{CONFIG_FILE} was edited after the run was made ("
            f"{what or f'identity {recorded} ({where}) -> {runformat.identity_hash(now)}'}): "
            "its metrics are of the original config")


def check_config(run_dir: str) -> None:
    """Refuses (ConfigError, one line) a run whose config.yaml was edited after it was made
    (`config_edited`): what reads its metrics as that config's would misdescribe them."""
    from pblrl_jax.runs.errors import ConfigError

    edited = config_edited(run_dir)
    if edited:
        raise ConfigError(f"{edited}; revert the edit (or start a new run with `pblrl run`)")


def checkpoint_steps(run_dir: str) -> list[int]:
    d = os.path.join(run_dir, CHECKPOINT_DIR)
    if not os.path.isdir(d):
        return []
    return sorted(int(n) for n in os.listdir(d)
                  if n.isdigit() and os.path.isdir(os.path.join(d, n)))


def chunk_name(start: int, end: int) -> str:
    """metrics/'s file name of tasks [start, end)."""
    return f"chunk_{start:08d}_{end:08d}.npz"


def list_chunks(run_dir: str) -> list[tuple[int, int, str]]:
    """[(start, end, path)] of the metrics files, by start."""
    d = os.path.join(run_dir, METRICS_DIR)
    out = []
    if os.path.isdir(d):
        for name in os.listdir(d):
            if name.startswith("chunk_") and name.endswith(".npz"):
                try:
                    a, b = name[len("chunk_"):-len(".npz")].split("_")
                    out.append((int(a), int(b), os.path.join(d, name)))
                except ValueError:
                    continue
    return sorted(out)


# ----------------------------------------------------------------------------------------------
# Certificates


def write_certificate(run_dir: str, cert: dict) -> None:
    """certificate.json (the latest) and certificates/<tasks done>.json (one per checkpoint)."""
    write_json(os.path.join(run_dir, CERTIFICATE_FILE), cert)
    os.makedirs(os.path.join(run_dir, CERTIFICATES_DIR), exist_ok=True)
    write_json(os.path.join(run_dir, CERTIFICATES_DIR, f"{int(cert['tasks_done']):08d}.json"),
               cert)


def read_certificates(run_dir: str) -> list[dict]:
    """The certificates of `run_dir`, oldest first: certificates/*.json, else certificate.json."""
    paths = sorted(glob.glob(os.path.join(run_dir, CERTIFICATES_DIR, "*.json")))
    if not paths:
        paths = [os.path.join(run_dir, CERTIFICATE_FILE)]
    out = []
    for path in paths:
        try:
            out.append(read_json(path))
        except (OSError, ValueError):
            continue
    return sorted(out, key=lambda c: c.get("tasks_done", 0))
