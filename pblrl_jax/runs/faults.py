"""What a failed run says and records: a checkpoint write that failed, a full disk (true to
what is left on disk), and seeds whose parameters stopped being finite (`on_diverge`). Each
ends in one line naming the file or seed and the command that continues."""

from __future__ import annotations

import os
from typing import Optional

from pblrl_jax.runs import devices, rundir
from pblrl_jax.runs.errors import CheckpointError
from pblrl_jax.runs.runformat import RunSpec


def on_disk(run_dir: str) -> list[int]:
    """The checkpoints complete on disk (never the runner's memory of the saves it started)."""
    from pblrl_jax.runs.checkpoint import committed_steps

    return committed_steps(rundir.RunPaths(run_dir).checkpoints)

def fail_checkpoint(run_dir: str, step: int, e: BaseException) -> CheckpointError:
    from pblrl_jax.runs.checkpoint import short_error

    steps = [k for k in on_disk(run_dir) if k != step]
    intact = (f"the latest checkpoint on disk is at task {steps[-1]}" if steps
              else "no checkpoint is on disk")
    return CheckpointError(
        f"{rundir.RunPaths(run_dir).checkpoints}: writing the checkpoint at task {step} failed "
        f"({short_error(e)}); {intact}: fix the cause and `pblrl resume {run_dir}`")

def failed_write(run_dir: str, e: BaseException) -> str:
    """What a write that failed for lack of space was writing, named as the run directory's
    file (a temporary as the file it was to become)."""
    import re

    m = re.search(r"checkpoints/(\d+)\.orbax-checkpoint-tmp", str(e))
    if m:
        return f"the checkpoint at task {m.group(1)}"
    named = e
    while named is not None and not getattr(named, "filename", None):
        named = named.__cause__ or named.__context__
    if named is None:  # orbax/tensorstore name no file in some of their errors
        return "a checkpoint" if not isinstance(e, OSError) else "a file of the run"
    rel = os.path.relpath(os.path.abspath(named.filename), os.path.abspath(run_dir))
    head, name = os.path.split(rel)
    name = re.sub(r"\.tmp\d+$", "", name[1:] if name.startswith(".chunk_") else name)
    return os.path.join(head, name)

def disk_full(run_dir: str, spec: RunSpec, e: BaseException, write_progress=None,
               what: Optional[str] = None):
    """The one line of a write that failed for lack of space, true to the disk: the partial
    checkpoint is removed (orbax's temporary, freeing its space), the checkpoints complete on
    disk are listed, and progress.json records "failed: disk full" if it can still be
    written."""
    from pblrl_jax.runs.checkpoint import remove_partial
    from pblrl_jax.runs.errors import DiskFull

    remove_partial(rundir.RunPaths(run_dir).checkpoints)
    steps = on_disk(run_dir)
    if steps and steps[-1] >= spec.tasks:
        where = (f"the run's last checkpoint (task {steps[-1]}) is on disk: free space, then "
                 f"`pblrl resume {run_dir}` writes what is missing")
    elif steps:
        where = (f"the latest checkpoint on disk is at task {steps[-1]}: free space, then "
                 f"`pblrl resume {run_dir}` continues from it")
    elif rundir.is_run_dir(run_dir) or rundir.never_started(run_dir):
        where = (f"no checkpoint is on disk yet: free space, then `pblrl resume {run_dir}` "
                 "starts it at task 0")
    else:  # config.yaml itself could not be written
        where = "nothing of the run is on disk: free space, then run it again"
    msg = f"{run_dir}: disk full writing {what or failed_write(run_dir, e)}; {where}"
    if write_progress is not None:
        try:
            write_progress("failed: disk full", message=msg)
        except Exception:
            msg += " (progress.json could not be updated)"
    return DiskFull(msg)

def diverged_seeds(m: dict, start: int, known: dict) -> dict:
    """{seed: first task} of the seeds whose method state left the finite numbers in the
    chunk of tasks [start, ...) (the loop's `finite` metric), leaving out those in `known`."""
    import numpy as np

    ok = np.asarray(m.get("finite", True))
    if ok.all():
        return {}
    out = {}
    for seed in np.nonzero(~ok.all(axis=1))[0]:
        if int(seed) not in known:
            out[int(seed)] = start + int(np.argmin(ok[seed]))
    return out

def healthy(m: dict, diverged: dict):
    """bool[S]: the seeds not diverged; None (all seeds) when every seed diverged."""
    import numpy as np

    n = next(iter(m.values())).shape[0]
    ok = np.array([i not in diverged for i in range(n)])
    return ok if ok.any() else None  # all diverged: the statistics of all, for the record

def diverge_message(state, newly: dict, last_ckpt: int, others: bool) -> str:
    """One line on the first newly diverged seed: its task and non-finite state leaves."""
    import jax
    import numpy as np

    seed, t = min(newly.items(), key=lambda kv: (kv[1], kv[0]))
    # The seed's row where this process holds it (never a collective: on several processes
    # process 0 alone writes this message; a seed held by another one names no leaf).
    rows = [(p, devices.local_row(x, seed)) for p, x in
            jax.tree_util.tree_flatten_with_path(state.method)[0]]
    bad = [jax.tree_util.keystr(p) for p, x in rows
           if x is not None and not np.all(np.isfinite(np.asarray(x, np.float64)))]
    what = ", ".join(f"method{b}" for b in bad[:4]) + (" ..." if len(bad) > 4 else "")
    more = f" (and seeds {sorted(set(newly) - {seed})})" if len(newly) > 1 else ""
    return (f"diverged: seed {seed}, task {t}: non-finite {what or 'state'}{more}; the last "
            f"finite checkpoint is at task {last_ckpt} (lower alpha/beta and start again, or "
            f"`pblrl resume --step` from an earlier checkpoint"
            + ("; on_diverge: continue runs the other seeds on)" if others else
               "; every seed diverged)"))

def diverged_extra(s) -> dict:
    """progress.json's record of the diverged seeds ({seed: first non-finite task})."""
    if not s.diverged:
        return {}
    return {"diverged_seeds": {str(k): v for k, v in sorted(s.diverged.items())}}
