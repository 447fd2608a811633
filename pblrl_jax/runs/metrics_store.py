"""A run's metrics on disk: the chunk files of metrics/ (written atomically, one per chunk), their
SHA-256 index and the check every reader makes of them (`checked_chunks`: damaged, missing,
doubled or stray chunks are a one-line `DamagedMetrics` naming the file and the remedy), what
`resume` and `resume --repair` drop or recompute, and summary.json computed from them.

metrics/index.jsonl records the SHA-256 of every chunk when it is written, one JSON line per
chunk ({"file": name, "sha256": hex}), appended after the chunk is renamed into place and
before progress.json counts its tasks. Appending keeps a chunk's cost O(1) (a rewritten
index would cost O(chunks) per chunk). A later line for the same file wins (a recomputed
chunk); a torn last line (a kill mid-append) is ignored: its chunk lies past progress.json's
tasks_done, which `pblrl resume` drops. Run directories from before the index have none:
their chunks are checked for coverage and readability only, and `resume` writes the index
from the checkpoint's digests.
"""

from __future__ import annotations

import json
import os
import time
from typing import Optional

import numpy as np

from pblrl_jax.runs import rundir, runformat
from pblrl_jax.runs.errors import DamagedMetrics
from pblrl_jax.runs.rundir import CHECKPOINT_DIR, METRICS_DIR, PROGRESS_FILE, SUMMARY_FILE
from pblrl_jax.runs.runformat import named_error as _named
from pblrl_jax.runs.runformat import replacing as _replacing


METRICS_INDEX = "index.jsonl"


def read_index(run_dir: str) -> Optional[dict]:
    """{chunk file name: SHA-256} from metrics/index.jsonl; None when the run has no index
    (written before it existed). Raises DamagedMetrics when a complete line is not valid."""
    path = os.path.join(run_dir, METRICS_DIR, METRICS_INDEX)
    try:
        with open(path, "rb") as f:
            text = f.read().decode("utf-8", errors="replace")
    except FileNotFoundError:
        return None
    lines = text.split("\n")
    out = {}
    for i, line in enumerate(lines[:-1]):  # the last piece has no newline: torn, or empty
        try:
            entry = json.loads(line)
            out[str(entry["file"])] = str(entry["sha256"])
        except (ValueError, KeyError, TypeError):
            raise DamagedMetrics(
                f"{path} is damaged (line {i + 1} is not a chunk record)", path, 0,
                "index") from None
    return out


def _append_index(run_dir: str, name: str, digest: str) -> None:
    path = os.path.join(run_dir, METRICS_DIR, METRICS_INDEX)
    try:
        with open(path, "a") as f:
            f.write(json.dumps({"file": name, "sha256": digest}) + "\n")
            f.flush()
            os.fsync(f.fileno())
    except OSError as e:
        raise _named(e, path)


def write_index(run_dir: str, digests: dict) -> None:
    """Replaces metrics/index.jsonl (atomically) by `digests` ({file name: SHA-256})."""
    d = os.path.join(run_dir, METRICS_DIR)
    os.makedirs(d, exist_ok=True)
    path = os.path.join(d, METRICS_INDEX)
    with _replacing(path, os.path.join(d, f".{METRICS_INDEX}.tmp{os.getpid()}")) as tmp, \
            open(tmp, "w") as f:
        f.writelines(json.dumps({"file": n, "sha256": digests[n]}) + "\n"
                     for n in sorted(digests))
        f.flush()
        os.fsync(f.fileno())


def _progress_tasks(run_dir: str) -> Optional[int]:
    try:
        return int(rundir.read_json(os.path.join(run_dir, PROGRESS_FILE))["tasks_done"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _damaged(run_dir: str, path: str, what: str, first_task: int,
             kind: str) -> "DamagedMetrics":
    return DamagedMetrics(f"{path} {what}: {repair_hint(run_dir, first_task)}", path,
                          first_task, kind)


def repair_hint(run_dir: str, first_task: int) -> str:
    """The remedy for metrics damaged from task `first_task` on: `resume --repair` from the
    last checkpoint at or before it (task 0 is always reproducible: a fresh start)."""
    if not os.path.isdir(os.path.join(run_dir, CHECKPOINT_DIR)):
        return ("this run has no checkpoints to recompute it from (a sweep point or a saved "
                "API run): run it again")
    before = [s for s in rundir.checkpoint_steps(run_dir) if s <= first_task]
    frm = f"the checkpoint at task {before[-1]}" if before else "task 0"
    return f"`pblrl resume {run_dir} --repair` recomputes it from {frm}"


def _load_chunk(run_dir: str, a: int, b: int, path: str, digests: Optional[dict]) -> dict:
    """The arrays of one chunk, read once: checked against its recorded SHA-256 (when the run
    has an index) and for the shape [S, b - a, ...]."""
    import hashlib
    import io
    import zipfile

    name = os.path.basename(path)
    with open(path, "rb") as f:
        data = f.read()
    if digests is not None and hashlib.sha256(data).hexdigest() != digests[name]:
        raise _damaged(run_dir, path, f"is damaged (its SHA-256 differs from the one recorded "
                                      f"in {METRICS_DIR}/{METRICS_INDEX} when it was written)",
                       a, "damaged")
    try:
        with np.load(io.BytesIO(data)) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as e:
        raise _damaged(run_dir, path, f"is damaged (unreadable: {type(e).__name__})", a,
                       "damaged") from None
    if not arrays or any(v.ndim < 2 or v.shape[1] != b - a for v in arrays.values()):
        raise _damaged(run_dir, path, f"is damaged (its arrays do not hold tasks {a}-{b})", a,
                       "damaged")
    return arrays


def checked_chunks(run_dir: str, tasks_done: Optional[int] = None,
                   load: bool = True) -> list[tuple[int, int, str, Optional[dict]]]:
    """The chunks that make up tasks [0, tasks_done), each checked: [(start, end, path,
    arrays)] (arrays None unless `load`; the digest is checked only when loading).

    `tasks_done` defaults to progress.json's (None there: every contiguous chunk). Chunks
    starting at or past it are the chunk in flight, or a killed session's leftovers that
    `pblrl resume` drops: not read. Raises DamagedMetrics, naming the file and the remedy, for
    a gap (a missing chunk, also at the end), an overlap, a chunk not in the index (a stray
    file), or a chunk whose bytes differ from its recorded SHA-256 or cannot be read.
    """
    if tasks_done is None:
        tasks_done = _progress_tasks(run_dir)
    digests = read_index(run_dir)
    d = os.path.join(run_dir, METRICS_DIR)
    chunks = [c for c in rundir.list_chunks(run_dir) if tasks_done is None or c[0] < tasks_done]
    if digests is not None:  # name the stray file, not the genuine chunk it overlaps
        for a, b, path in chunks:
            if os.path.basename(path) not in digests:
                raise DamagedMetrics(
                    f"{path} was not written by this run (it is not in {METRICS_DIR}/"
                    f"{METRICS_INDEX}; a stray copy?): move it out of {d}", path, a, "stray")
    out, end, prev = [], 0, None
    for a, b, path in chunks:
        if a > end:
            raise _damaged(run_dir, d, f"has no chunk for tasks {end}-{a} (missing before "
                                       f"{os.path.basename(path)})", end, "missing")
        if a < end or b <= a:
            raise _damaged(run_dir, path, f"overlaps {os.path.basename(prev)} (tasks "
                                          f"{a}-{min(b, end)} twice)", a, "overlap")
        out.append((a, b, path, _load_chunk(run_dir, a, b, path, digests) if load else None))
        end, prev = b, path
    if tasks_done is not None and end < tasks_done:
        raise _damaged(run_dir, d, f"has no chunk for tasks {end}-{tasks_done} (progress.json "
                                   f"counts {tasks_done} tasks done)", end, "missing")
    return out


def check_metrics(run_dir: str) -> int:
    """Raises DamagedMetrics if the run's metrics are damaged; returns the tasks covered."""
    chunks = checked_chunks(run_dir)
    return chunks[-1][1] if chunks else 0


def first_damaged_task(run_dir: str, tasks_done: Optional[int] = None) -> Optional[int]:
    """The first task whose metrics are damaged, missing or doubled; None when intact."""
    try:
        checked_chunks(run_dir, tasks_done)
    except DamagedMetrics as e:
        return e.first_task
    return None


def load_metrics(run_dir: str, check_config: bool = True) -> tuple[dict, int]:
    """(metrics concatenated over the chunks of tasks [0, tasks done), tasks covered), every
    chunk checked (`checked_chunks`): damage is a one-line DamagedMetrics, never a part; and
    a config.yaml edited after the run was made, a one-line ConfigError (`rundir.check_config`;
    `check_config=False`: the run's own writer, or a reader that warns instead)."""
    if check_config:
        rundir.check_config(run_dir)
    parts = checked_chunks(run_dir)
    if not parts:
        return {}, 0
    arrays = [p[3] for p in parts]
    return {k: np.concatenate([p[k] for p in arrays], axis=1) for k in arrays[0]}, parts[-1][1]


def file_digest(path: str) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_chunk(run_dir: str, start: int, end: int, metrics: dict) -> tuple[str, str]:
    """Writes the metrics of tasks [start, end) atomically and records its SHA-256 in the
    index; returns (file name, SHA-256)."""
    d = os.path.join(run_dir, METRICS_DIR)
    os.makedirs(d, exist_ok=True)
    name = rundir.chunk_name(start, end)
    path = os.path.join(d, name)
    with _replacing(path, os.path.join(d, f".{name}.tmp{os.getpid()}")) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **metrics)
            f.flush()
            os.fsync(f.fileno())
        digest = file_digest(tmp)
    _append_index(run_dir, name, digest)
    return name, digest


def reconcile_metrics(run_dir: str, tasks_done: int, expected: dict, say=None) -> dict:
    """Makes the metrics files match a checkpoint at `tasks_done` whose recorded files are
    `expected` ({name: sha256}): `verify_metrics`, then `drop_metrics_after`."""
    verify_metrics(run_dir, tasks_done, expected)
    return drop_metrics_after(run_dir, tasks_done, expected, say)


def verify_metrics(run_dir: str, tasks_done: int, expected: dict) -> None:
    """Checks the chunks up to a checkpoint at `tasks_done` against the files it recorded
    (`expected`, {name: sha256}); raises DamagedMetrics, touching nothing."""
    present = {os.path.basename(p): p for a, b, p in rundir.list_chunks(run_dir)
               if b <= tasks_done}
    missing = sorted(set(expected) - set(present))
    extra = sorted(set(present) - set(expected))
    if missing or extra:
        first = min(int(n[len("chunk_"):].split("_")[0]) for n in missing + extra)
        raise DamagedMetrics(
            f"{run_dir}: the metrics files do not match the checkpoint at task {tasks_done} "
            f"(missing: {missing[:3]}, unexpected: {extra[:3]}): "
            f"{repair_hint(run_dir, first)}", os.path.join(run_dir, METRICS_DIR), first,
            "missing" if missing else "stray")
    for name, digest in sorted(expected.items()):
        if file_digest(present[name]) != digest:
            first = int(name[len("chunk_"):].split("_")[0])
            raise DamagedMetrics(
                f"{present[name]} changed since the checkpoint at task {tasks_done} (SHA-256 "
                f"mismatch): {repair_hint(run_dir, first)}", present[name], first, "damaged")


def drop_metrics_after(run_dir: str, tasks_done: int, expected: dict, say=None) -> dict:
    """Drops the chunks past a checkpoint at `tasks_done` (and half-written files) and writes
    the index of the chunks it recorded (`expected`); returns a copy of `expected`. Called
    only once the checkpoint and the chunks before it are known good."""
    d = os.path.join(run_dir, METRICS_DIR)
    if os.path.isdir(d):
        for name in os.listdir(d):
            if name.startswith(".chunk_") or name.startswith(f".{METRICS_INDEX}.tmp"):
                os.remove(os.path.join(d, name))  # a write killed half-way
    dropped = []
    for a, b, path in rundir.list_chunks(run_dir):
        if b > tasks_done:
            os.remove(path)
            dropped.append(os.path.basename(path))
    if dropped and say is not None:
        say(f"  dropped {len(dropped)} metrics chunk(s) past the checkpoint at task "
            f"{tasks_done}: {dropped[0]}{' ...' if len(dropped) > 1 else ''}")
    write_index(run_dir, expected)
    return dict(expected)


def write_summary(run_dir: str, config, wall_s: float, compile_s: float,
                  extra: Optional[dict] = None, drop_seeds=()) -> Optional[dict]:
    """summary.json from the metrics on disk (None when there are none yet), over the seeds
    not in `drop_seeds` (those that diverged: `extra` names them)."""
    from pblrl_jax.core.metrics import summarize

    metrics, covered = load_metrics(run_dir, check_config=False)  # the run writing its own
    if not covered:
        return None
    if drop_seeds:
        metrics = {k: np.delete(v, list(drop_seeds), axis=0) for k, v in metrics.items()}
        if not next(iter(metrics.values())).shape[0]:
            return None
    s = summarize(config, metrics, wall_s=wall_s, compile_s=compile_s)
    s.update(extra or {})
    rundir.write_json(os.path.join(run_dir, SUMMARY_FILE), s)
    return s


def read_summary(run_dir: str) -> Optional[dict]:
    """summary.json, or None when it is missing or not valid JSON (then rewritten by resume)."""
    try:
        s = rundir.read_json(os.path.join(run_dir, SUMMARY_FILE))
    except (OSError, ValueError):
        return None
    return s if isinstance(s, dict) else None


def write_finished_run(run_dir: str, spec: "runformat.RunSpec", metrics: dict, wall_s: float,
                       compile_s: float, header: str, extra_summary: Optional[dict] = None,
                       extra_progress: Optional[dict] = None) -> dict:
    """A whole run written at once (no checkpoints): config.yaml, metrics, summary.json,
    progress.json. Used by `experiment.save` and by each point of `pblrl sweep`."""
    os.makedirs(run_dir, exist_ok=True)
    rundir.write_config(run_dir, spec, header)
    n_tasks = int(metrics["steps"].shape[1])
    write_chunk(run_dir, 0, n_tasks, metrics)
    summary = write_summary(run_dir, spec.config, wall_s, compile_s, extra_summary)
    progress = {"status": "finished", "tasks_done": n_tasks, "tasks": spec.tasks,
                "seeds": spec.seeds, "run_s": wall_s - compile_s, "compile_s": compile_s,
                "env_steps": int(np.sum(metrics["steps"])), "sessions": 1,
                "identity_hash": spec.identity_hash(), "updated_at": time.time()}
    progress.update(extra_progress or {})
    rundir.write_progress(run_dir, progress)
    return summary
