"""Where a run starts: fresh (config.yaml and progress.json written before anything compiles)
or from a checkpoint (the config checked against the checkpoint's identity once, before its
arrays are read; later checkpoints and metrics discarded only once it restored intact), made
by every process of a multi-process run at the same point. Also what tools that read a run
restore (`load_checkpoint`), and `resume --repair`'s starting point."""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Optional

from pblrl_jax.runs import devices, faults, metrics_store, peers, rundir, runformat
from pblrl_jax.runs.distributed import StartSync, primary_does, say
from pblrl_jax.runs.errors import CheckpointError, ConfigError, RunDirError
from pblrl_jax.runs.runformat import RunSpec


def make_trainer(spec: RunSpec):
    """The run's Trainer; a plug-in method's step is first checked against its declared shapes
    (`loop.check_step`, ~1 s of tracing, so not for the built-in methods: their tests do)."""
    from pblrl_jax.core import methods
    from pblrl_jax.core.loop import check_step, make_train

    try:
        with peers.busy("building the trainer"):
            trainer = make_train(spec.config)
            if spec.config.method not in methods.BUILTIN:
                check_step(trainer)
        return trainer
    except ValueError as e:
        raise ConfigError(f"method={spec.config.method!r} with env={spec.config.env!r} "
                          f"cannot be built: {e}") from None

@dataclasses.dataclass
class Start:
    """Where a run stands when the loop starts: fresh, or restored from a checkpoint."""

    state: object
    done: int
    digests: dict  # metrics file name -> SHA-256, as recorded in the checkpoint
    totals: dict  # run_s, compile_s, env_steps over all sessions
    progress: dict
    ckpt: object
    fresh: bool
    diverged: dict = dataclasses.field(default_factory=dict)  # seed -> first non-finite task

def fresh(run_dir: str, spec: RunSpec, trainer, sync: StartSync) -> Start:
    with peers.busy("writing the run's config"):
        os.makedirs(run_dir, exist_ok=True)
        rundir.write_config(run_dir, spec, header=(
            f"Resolved by `pblrl run` on {time.strftime('%Y-%m-%d %H:%M:%S')}.\n"
            "`pblrl resume` refuses this file if a Config field or seeds differ from the\n"
            "checkpoint's; tasks, chunk, checkpoint_every and keep may be changed (e.g. to\n"
            "extend a finished run), and so may prior_history (PB-LRL's priors kept for\n"
            "span certificates)."))
        progress = {"status": "starting", "tasks_done": 0, "tasks": spec.tasks,
                    "seeds": spec.seeds, "identity_hash": spec.identity_hash(),
                    "started_at": time.time(), "sessions": 0, "run_s": 0.0, "compile_s": 0.0,
                    "env_steps": 0}
        # Written now, beside config.yaml and before anything compiles (init below, run_chunk
        # later): a kill from here on leaves a run directory that `pblrl resume` starts at 0.
        rundir.write_progress(run_dir, progress)
    sync.ok(0, None)
    state, _, ckpt = shared_start(run_dir, spec, trainer, None)
    return Start(state=state, done=0, digests={},
                    totals={"run_s": 0.0, "compile_s": 0.0, "env_steps": 0}, progress=progress,
                    ckpt=ckpt, fresh=True)

def _check_identity(run_dir: str, meta: dict, spec: RunSpec) -> None:
    diffs = runformat.diff_identity(meta.get("identity", {}), spec.identity())
    if diffs or meta.get("identity_hash") != spec.identity_hash():
        lines = "; ".join(f"{k}: {a!r} (checkpoint) -> {b!r} (config.yaml)" for k, a, b in diffs)
        raise ConfigError(
            f"{rundir.RunPaths(run_dir).config} differs from the config the checkpoint was made "
            f"with: {lines or 'identity hash differs'}. Resuming would not reproduce the run: "
            "revert the edit, or start a new run with `pblrl run`.")

def restore(run_dir: str, spec: RunSpec, trainer, step: Optional[int] = None,
            sharded: bool = False):
    """(state, meta, Checkpointer) of the checkpoint at `step` (default latest), the config
    checked against it once, before the arrays are read. `sharded`: a multi-process run's
    collective restore, each process reading its own shards of the seeds
    (`devices.shard_leading`'s placement) where the checkpoint has this run's layout. A
    checkpoint of a multi-process run whose seeds did not divide over its devices holds
    padding lanes (rows past the seeds): restored onto another layout (one process, another
    process count, or its own: the driver pads anew) it is read whole and cut to the seeds,
    so any process count resumes it."""
    import jax.numpy as jnp

    from pblrl_jax.runs.checkpoint import Checkpointer

    with peers.busy("initialising the seeds' state"):
        template = trainer.init(jnp.asarray(spec.seed_ids))
    ckpt = Checkpointer(rundir.RunPaths(run_dir).checkpoints, keep=spec.keep, create=False,
                        sharded=sharded)
    rows, keep_layout = spec.seeds, False
    try:
        steps = ckpt.steps()
        if steps and (step is None or step in steps):
            meta = ckpt.read_meta(step if step is not None else steps[-1])
            _check_identity(run_dir, meta, spec)
            rows = saved_rows(meta, spec.seeds)
        template = devices.pad_rows(template, rows)
        keep_layout = sharded and rows == spec.seeds == devices.padded_rows(spec.seeds)
        if keep_layout:
            template = devices.shard_leading(template)
        state, meta = ckpt.restore(template, step)
    except BaseException:
        ckpt.close(quiet=True)
        raise
    if rows != spec.seeds and not keep_layout:  # padding lanes of another layout: dropped
        state = jax_tree_cut(state, spec.seeds)
    return state, meta, ckpt


def saved_rows(meta: dict, seeds: int) -> int:
    """The rows of a checkpoint's state (`seeds`, or more: padding lanes) from its meta."""
    shapes = meta.get("structure", {}).get("shapes") or [[seeds]]
    rows = int(shapes[0][0]) if shapes[0] else seeds
    return rows if rows > seeds else seeds


def jax_tree_cut(tree, n: int):
    import jax

    return jax.tree.map(lambda x: x[:n], tree)


def work_split(spec: RunSpec, label: str) -> str:
    """One line saying which seeds each process runs (several processes; else "")."""
    if not devices.multi_process():
        return ""
    rows = devices.layout(spec.seeds)
    lanes = max(b - a for a, b in rows)
    a0 = spec.seed_start
    parts = ", ".join(f"{a0 + min(a, spec.seeds)}:{a0 + min(b, spec.seeds)}" if a < spec.seeds
                      else "padding only" for a, b in rows)
    pad = devices.padded_rows(spec.seeds) - spec.seeds
    return (f"{label}: {spec.seeds} seeds on {len(rows)} processes, {lanes} lanes each: "
            f"seeds {parts} (process 0, 1, ...)"
            + (f"; {pad} padding lane{'s repeat' if pad > 1 else ' repeats'} seed "
               f"{a0 + spec.seeds - 1}" if pad else ""))


def _peek(run_dir: str, spec: RunSpec, step: Optional[int]) -> tuple[dict, int]:
    """(meta, step) of the checkpoint to resume from (`step`, default the latest), its config
    checked against `spec`, without reading its arrays: process 0's checks before the other
    processes are told to restore it."""
    from pblrl_jax.runs.checkpoint import Checkpointer

    ckpt = Checkpointer(rundir.RunPaths(run_dir).checkpoints, keep=spec.keep, create=False)
    try:
        step = ckpt.resolve_step(step)
        meta = ckpt.read_meta(step)
        _check_identity(run_dir, meta, spec)
        return meta, step
    finally:
        ckpt.close(quiet=True)

def shared_start(run_dir: str, spec: RunSpec, trainer, step: Optional[int],
                  before_open=None) -> tuple:
    """(state, meta or None, Checkpointer): the state to run from and the checkpointer that
    saves it, made by every process of a multi-process run at the same point (collectives):
    the checkpoint at `step` restored, each process its own shards (`step` None: fresh from
    `trainer.init`), then `before_open()` on process 0 alone while the others wait (its
    deletes of later checkpoints), then the checkpointer of the saves, every process writing
    its own shards. One process: the same, locally."""
    import jax.numpy as jnp

    from pblrl_jax.runs.checkpoint import Checkpointer

    meta = None
    peers.set_hint(f"continue with `pblrl resume {run_dir} --distributed` on every process")
    say(peers.quiet(), work_split(spec, spec.name or os.path.basename(os.path.normpath(run_dir))))
    if step is None:
        with peers.busy("initialising the seeds' state"):
            state = trainer.init(jnp.asarray(spec.seed_ids))
    else:
        state, meta, ckpt = restore(run_dir, spec, trainer, step, sharded=True)
        ckpt.close()
    if devices.padded_rows(spec.seeds) == spec.seeds:  # else the driver pads and places it
        state = devices.shard_leading(state)  # one process's checkpoint restores whole
    primary_does(before_open or (lambda: None), "to prepare the run's checkpoints")
    return state, meta, Checkpointer(rundir.RunPaths(run_dir).checkpoints, keep=spec.keep,
                                     sharded=True)

def resumed(run_dir: str, spec: RunSpec, trainer, step: Optional[int], quiet: bool,
             label: str, sync: StartSync) -> Start:
    from pblrl_jax.runs.checkpoint import Checkpointer

    with peers.busy("checking the run before it resumes"):
        progress = rundir.read_progress(run_dir)
        meta, step = _peek(run_dir, spec, step)
        done = int(meta["tasks_done"])
        if spec.tasks < done:
            raise ConfigError(f"{rundir.RunPaths(run_dir).config}: tasks={spec.tasks} is below "
                              f"the {done} tasks already done")
        expected = meta.get("metrics_files", {})
        metrics_store.verify_metrics(run_dir, done, expected)
    sync.ok(done, step)

    def discard() -> dict:
        """Process 0, once the checkpoint restored intact (everything checked before anything
        is deleted: a refused resume leaves it all): the checkpoints after it (resume --step K:
        they would collide with the new ones) and the metrics past it; the digests kept."""
        ck = Checkpointer(rundir.RunPaths(run_dir).checkpoints, keep=spec.keep, create=False)
        try:
            newer = [s for s in ck.steps() if s > done]
            if newer:
                say(quiet, f"{label}: discarding the checkpoints after task {done}: {newer}")
                ck.delete(newer)
        finally:
            ck.close(quiet=True)
        return metrics_store.drop_metrics_after(run_dir, done, expected, say=lambda m: say(quiet, m))

    digests = {}

    def before_open() -> None:
        digests.update(discard())

    state, meta, ckpt = shared_start(run_dir, spec, trainer, step, before_open)
    diverged = {}  # on_diverge=continue: the seeds marked so far, from the metrics on disk
    for a, _, _, m in metrics_store.checked_chunks(run_dir, done):
        diverged.update(faults.diverged_seeds(m, a, diverged))
    totals = dict(meta.get("totals", {"run_s": 0.0, "compile_s": 0.0, "env_steps": 0}))
    progress["tasks"] = spec.tasks
    say(quiet, f"{label}: resuming from the checkpoint at task {done}/{spec.tasks}")
    return Start(state=state, done=done, digests=digests, totals=totals, progress=progress,
                    ckpt=ckpt, fresh=False, diverged=diverged)

def repair_step(run_dir: str, quiet: bool, label: str) -> tuple[bool, Optional[int]]:
    """(fresh, step) of `resume --repair`: the loop is deterministic, so the chunks from the
    last checkpoint at or before the first damaged task on are recomputed bit for bit (fresh
    from task 0 when no kept checkpoint is that early). Intact metrics: a plain resume."""
    first = metrics_store.first_damaged_task(run_dir)
    if first is None:
        say(quiet, f"{label}: metrics intact, nothing to repair")
        return False, None
    before = [s for s in rundir.checkpoint_steps(run_dir) if s <= first]
    say(quiet, f"{label}: metrics damaged from task {first}: recomputing from "
               + (f"the checkpoint at task {before[-1]}" if before else "task 0"))
    return (False, before[-1]) if before else (True, None)

def load_checkpoint(run_dir: str, step: Optional[int] = None, trainer=None):
    """(RunSpec, Trainer, LoopState, tasks_done) of a run's checkpoint (default latest), for
    tools that read a run (certify). `trainer`: this run's, from an earlier call (certify
    --all reads every checkpoint with one trainer, so its compiled programs are reused)."""
    if not rundir.is_run_dir(run_dir):
        raise RunDirError(f"{run_dir} is not a pblrl run directory (no config.yaml/progress.json)")
    spec = rundir.read_spec(run_dir)
    if not os.path.isdir(rundir.RunPaths(run_dir).checkpoints):
        raise CheckpointError(f"{run_dir} has no checkpoints/ (a sweep point, a saved API run, "
                              "or a run stopped before its first checkpoint): nothing to restore")
    trainer = make_trainer(spec) if trainer is None else trainer
    state, meta, ckpt = restore(run_dir, spec, trainer, step)
    ckpt.close(quiet=True)
    return spec, trainer, state, int(meta["tasks_done"])
