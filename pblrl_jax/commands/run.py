"""`pblrl run` and `pblrl resume`: set a run directory up (fresh, or from its checkpoint), then
drive the loop through `driver.run_chunks`, checkpointing from its `on_chunk` hook and stopping on
SIGINT/SIGTERM through `should_stop`.

Task t's randomness is fold_in(seed key, t), so a resumed run's metrics are bit-identical to an
uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import signal
import socket
import sys
import threading
import time
from typing import Optional

from pblrl_jax.runs import devices, driver, footprint, rundir, runformat, experiment_file as yaml_config
from pblrl_jax.runs.errors import (CheckpointError, ConfigError, Diverged, Interrupted, PblrlError,
                              RunDirError, is_disk_full)
from pblrl_jax.runs.runformat import RunSpec
from pblrl_jax.runs.experiment_file import Experiment


def say(quiet: bool, msg: str) -> None:
    if not quiet and devices.is_primary():  # several processes: process 0 speaks for all
        print(msg, file=sys.stderr, flush=True)


class Abort(KeyboardInterrupt):
    """A second SIGINT/SIGTERM: stop at once; the exit status is 128 + `signum` (130 / 143)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def primary_does(fn, what: str):
    """`fn()` on process 0 alone (the one that writes the run directory); the other processes
    of a multi-process run wait for it (a collective) and, if it failed, fail with one line.
    On one process: `fn()`."""
    import numpy as np

    if not devices.multi_process():
        return fn()
    if devices.is_primary():
        try:
            out = fn()
        except BaseException:
            devices.broadcast(np.int32(0))
            raise
        devices.broadcast(np.int32(1))
        return out
    if not int(devices.broadcast(np.int32(0))):
        raise RunDirError(f"process 0 failed {what} (its message says why)")
    return None


class StartSync:
    """Process 0's start of a run, shared with the other processes: whether it started, the
    tasks done and the checkpoint to continue from (none: a fresh start); every process then
    restores its own shards of it (`_shared_start`). One process: nothing to share."""

    def __init__(self):
        self.sent = False

    def ok(self, done: int, step: Optional[int]) -> None:
        """Process 0: the run starts at `done` from the checkpoint at `step` (None: fresh)."""
        import numpy as np

        self.sent = True
        if devices.multi_process():
            devices.broadcast(np.array([1, done, -1 if step is None else step], np.int32))

    def fail(self) -> None:
        """Process 0: the start failed (its error is raised there)."""
        import numpy as np

        if devices.multi_process() and not self.sent:
            self.sent = True
            devices.broadcast(np.array([0, 0, -1], np.int32))

    @staticmethod
    def receive() -> tuple[int, Optional[int]]:
        """Another process: (tasks done, checkpoint step or None) from process 0, or a one-line
        RunDirError."""
        import numpy as np

        ok, done, step = (int(v) for v in devices.broadcast(np.zeros(3, np.int32)))
        if not ok:
            raise RunDirError("process 0 could not start the run (its message says why)")
        return done, (None if step < 0 else step)


# Process 0's verdict on each chunk, told to the other processes (`_verdict`).
ABORT, GO, SAVE = 0, 1, 2


def _verdict(code: Optional[int] = None) -> int:
    """Process 0's verdict on the chunk just run (SAVE: every process takes part in the
    checkpoint now; GO: run on; ABORT: process 0 raises its error), told to every process (a
    collective): process 0 passes `code`, the others None. One process: `code`."""
    import numpy as np

    if not devices.multi_process():
        return code
    return int(devices.broadcast(np.int32(ABORT if code is None else code)))


class StopFlag:
    """Within `with StopFlag():`, SIGINT/SIGTERM ask the loop to stop after the current chunk.

    A second signal aborts at once (KeyboardInterrupt); kill -9 loses the chunk in progress
    and anything since the last checkpoint.
    """

    def __init__(self, quiet: bool = False):
        self.signum: Optional[int] = None
        self.quiet = quiet
        self._old = {}

    def _handler(self, signum, frame):
        if self.signum is not None:
            for s, h in self._old.items():
                signal.signal(s, h)
            raise Abort(signum)
        self.signum = signum
        print(f"\npblrl: got {signal.Signals(signum).name}: stopping after the current chunk "
              "and checkpointing (send it again to abort now)", file=sys.stderr, flush=True)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self._old[s] = signal.signal(s, self._handler)
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old = {}
        return False


def _value_text(v) -> str:
    """A frozen config value as the user wrote it: pairs as {k: v}, sequences as [a, b]
    (a gymnax family's task spec is a tuple of (field, ((dist, args), ...)) pairs)."""
    if isinstance(v, tuple) and v and all(isinstance(p, tuple) and len(p) == 2
                                          and isinstance(p[0], str) for p in v):
        return "{" + ", ".join(f"{k}: {_value_text(x)}" for k, x in v) + "}"
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_value_text(x) for x in v) + "]"
    if isinstance(v, float) or (isinstance(v, int) and not isinstance(v, bool)):
        return f"{v:g}"
    return str(v)


def describe(spec: RunSpec) -> str:
    from pblrl_jax.core.methods import uses_window

    cfg = spec.config
    kw = ", ".join(f"{k}={_value_text(v)}" for k, v in cfg.env_kwargs)
    n = f" N={cfg.N}" if uses_window(cfg.method) else ""
    a, b = spec.seed_range
    seeds = f"{spec.seeds} seeds" + (f" (ids {a}..{b - 1})" if a else "")
    return (f"{cfg.env}({kw}) method={cfg.method}{n}, {seeds} x {spec.tasks} "
            f"tasks, {cfg.cost_episodes}+{cfg.finetune_episodes} episodes/task, horizon "
            f"{cfg.horizon}")


def make_trainer(spec: RunSpec):
    """The run's Trainer; a plug-in method's step is first checked against its declared shapes
    (`loop.check_step`, ~1 s of tracing, so not for the built-in methods: their tests do)."""
    from pblrl_jax.core import methods
    from pblrl_jax.core.loop import check_step, make_train

    try:
        trainer = make_train(spec.config)
        if spec.config.method not in methods.BUILTIN:
            check_step(trainer)
        return trainer
    except ValueError as e:
        raise ConfigError(f"method={spec.config.method!r} with env={spec.config.env!r} "
                          f"cannot be built: {e}") from None


@dataclasses.dataclass
class RunOutcome:
    run_dir: str
    status: str  # finished | already_finished
    tasks_done: int
    run_s: float
    compile_s: float


@dataclasses.dataclass
class _Session:
    """Where a run stands when the loop starts: fresh, or restored from a checkpoint."""

    state: object
    done: int
    digests: dict  # metrics file name -> SHA-256, as recorded in the checkpoint
    totals: dict  # run_s, compile_s, env_steps over all sessions
    progress: dict
    ckpt: object
    fresh: bool
    diverged: dict = dataclasses.field(default_factory=dict)  # seed -> first non-finite task


def _fresh(run_dir: str, spec: RunSpec, trainer, sync: StartSync) -> _Session:
    os.makedirs(run_dir, exist_ok=True)
    rundir.write_config(run_dir, spec, header=(
        f"Resolved by `pblrl run` on {time.strftime('%Y-%m-%d %H:%M:%S')}.\n"
        "`pblrl resume` refuses this file if a Config field or seeds differ from the\n"
        "checkpoint's; tasks, chunk, checkpoint_every and keep may be changed (e.g. to\n"
        "extend a finished run), and so may prior_history (PB-LRL's priors kept for\n"
        "span certificates)."))
    progress = {"status": "starting", "tasks_done": 0, "tasks": spec.tasks, "seeds": spec.seeds,
                "identity_hash": spec.identity_hash(), "started_at": time.time(), "sessions": 0,
                "run_s": 0.0, "compile_s": 0.0, "env_steps": 0}
    # Written now, beside config.yaml and before anything compiles (init below, run_chunk
    # later): a kill from here on leaves a run directory that `pblrl resume` starts at task 0.
    rundir.write_progress(run_dir, progress)
    sync.ok(0, None)
    state, _, ckpt = _shared_start(run_dir, spec, trainer, None)
    return _Session(state=state, done=0, digests={},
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
    (`devices.shard_leading`'s placement)."""
    import jax.numpy as jnp

    from pblrl_jax.runs.checkpoint import Checkpointer

    template = trainer.init(jnp.asarray(spec.seed_ids))
    if sharded:
        template = devices.shard_leading(template)
    ckpt = Checkpointer(rundir.RunPaths(run_dir).checkpoints, keep=spec.keep, create=False,
                        sharded=sharded)
    try:
        steps = ckpt.steps()
        if steps and (step is None or step in steps):
            _check_identity(run_dir, ckpt.read_meta(step if step is not None else steps[-1]),
                            spec)
        state, meta = ckpt.restore(template, step)
    except BaseException:
        ckpt.close(quiet=True)
        raise
    return state, meta, ckpt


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


def _shared_start(run_dir: str, spec: RunSpec, trainer, step: Optional[int],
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
    if step is None:
        state = devices.shard_leading(trainer.init(jnp.asarray(spec.seed_ids)))
    else:
        state, meta, ckpt = restore(run_dir, spec, trainer, step, sharded=True)
        ckpt.close()
        state = devices.shard_leading(state)  # one process's checkpoint restores whole
    primary_does(before_open or (lambda: None), "to prepare the run's checkpoints")
    return state, meta, Checkpointer(rundir.RunPaths(run_dir).checkpoints, keep=spec.keep,
                                     sharded=True)


def _resumed(run_dir: str, spec: RunSpec, trainer, step: Optional[int], quiet: bool,
             label: str, sync: StartSync) -> _Session:
    from pblrl_jax.runs.checkpoint import Checkpointer

    progress = rundir.read_progress(run_dir)
    meta, step = _peek(run_dir, spec, step)
    done = int(meta["tasks_done"])
    if spec.tasks < done:
        raise ConfigError(f"{rundir.RunPaths(run_dir).config}: tasks={spec.tasks} is below the "
                          f"{done} tasks already done")
    expected = meta.get("metrics_files", {})
    rundir.verify_metrics(run_dir, done, expected)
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
        return rundir.drop_metrics_after(run_dir, done, expected, say=lambda m: say(quiet, m))

    digests = {}

    def before_open() -> None:
        digests.update(discard())

    state, meta, ckpt = _shared_start(run_dir, spec, trainer, step, before_open)
    diverged = {}  # on_diverge=continue: the seeds marked so far, from the metrics on disk
    for a, _, _, m in rundir.checked_chunks(run_dir, done):
        diverged.update(diverged_seeds(m, a, diverged))
    totals = dict(meta.get("totals", {"run_s": 0.0, "compile_s": 0.0, "env_steps": 0}))
    progress["tasks"] = spec.tasks
    say(quiet, f"{label}: resuming from the checkpoint at task {done}/{spec.tasks}")
    return _Session(state=state, done=done, digests=digests, totals=totals, progress=progress,
                    ckpt=ckpt, fresh=False, diverged=diverged)


def execute(run_dir: str, spec: RunSpec, *, fresh: bool, quiet: bool = False,
            stop: Optional[StopFlag] = None, step: Optional[int] = None, label: str = "",
            plot: bool = True, repair: bool = False) -> RunOutcome:
    """Runs (fresh=True) or resumes one run in `run_dir` up to `spec.tasks` tasks, holding the
    directory's lock throughout. `repair`: resume from the last checkpoint at or before the
    first damaged metrics chunk (`repair_step`), recomputing every chunk from there."""
    stop = stop or StopFlag(quiet)
    label = label or os.path.basename(os.path.normpath(run_dir))
    trainer = make_trainer(spec)
    if devices.multi_process():
        if spec.seed_groups != 1:
            raise ConfigError(f"{label}: seed_groups={spec.seed_groups}: a run on several "
                              "processes runs its seeds as one group (seed_groups 1)")
        if repair:
            raise ConfigError(f"{label}: --repair runs on one process (it rewrites the run "
                              "directory): repair first, then resume with --distributed")
        if not devices.is_primary():
            return _follow(run_dir, spec, trainer, stop)
    sync = StartSync()
    try:
        if not fresh:  # `pblrl run` checked its runs before preparing the directory
            done = rundir.read_progress(run_dir).get("tasks_done") if rundir.is_run_dir(
                run_dir) else 0
            footprint.check([(spec, trainer, spec.tasks - int(done or 0))], run_dir, label)
        os.makedirs(run_dir, exist_ok=True)
        with rundir.RunLock(run_dir):
            if repair:
                fresh, step = repair_step(run_dir, quiet, label)
                if fresh:  # no checkpoint before the damage: task 0 is the one reproducible start
                    for d in (rundir.METRICS_DIR, rundir.CHECKPOINT_DIR):
                        shutil.rmtree(os.path.join(run_dir, d), ignore_errors=True)
            if (not fresh and not rundir.checkpoint_steps(run_dir)
                    and not rundir.list_chunks(run_dir)):
                # Killed before its first checkpoint was committed: nothing to lose, start over.
                say(quiet, f"{label}: no checkpoint yet (it stopped before its first one): "
                           "starting at task 0")
                shutil.rmtree(rundir.RunPaths(run_dir).checkpoints, ignore_errors=True)
                fresh = True
            return _execute(run_dir, spec, trainer, fresh=fresh, quiet=quiet, stop=stop,
                            step=step, label=label, plot=plot, sync=sync)
    except BaseException:
        sync.fail()
        raise


def repair_step(run_dir: str, quiet: bool, label: str) -> tuple[bool, Optional[int]]:
    """(fresh, step) of `resume --repair`: the loop is deterministic, so the chunks from the
    last checkpoint at or before the first damaged task on are recomputed bit for bit (fresh
    from task 0 when no kept checkpoint is that early). Intact metrics: a plain resume."""
    first = rundir.first_damaged_task(run_dir)
    if first is None:
        say(quiet, f"{label}: metrics intact, nothing to repair")
        return False, None
    before = [s for s in rundir.checkpoint_steps(run_dir) if s <= first]
    say(quiet, f"{label}: metrics damaged from task {first}: recomputing from "
               + (f"the checkpoint at task {before[-1]}" if before else "task 0"))
    return (False, before[-1]) if before else (True, None)


def _agreed_stop(stop: StopFlag) -> bool:
    """Whether to stop before the next chunk: a signal on this process or, with several, on
    any (a collective; every process then stops after the same chunk)."""
    import signal as signal_mod

    if devices.multi_process() and devices.any_process(stop.signum is not None):
        stop.signum = stop.signum or signal_mod.SIGTERM
    return stop.signum is not None


def _follow(run_dir: str, spec: RunSpec, trainer, stop: StopFlag) -> RunOutcome:
    """A process other than 0 of a multi-process run: it writes no file of the run directory
    but its own shards of each checkpoint; it runs its share of the seeds in step with process
    0 (the same driver calls and checkpoints, so the same collectives), saving when process 0
    says so (`_verdict`)."""
    done, step = StartSync.receive()
    state, _, ckpt = _shared_start(run_dir, spec, trainer, step)
    last = done  # the last checkpoint, as process 0 counts it

    def on_chunk(st, ran: int, m: dict, dt: float) -> None:
        nonlocal state, last
        state = st
        code = _verdict()
        if code == ABORT:
            raise RunDirError(f"process 0 stopped the run after {done + ran} tasks (its "
                              "message says why)")
        if code == SAVE:
            ckpt.save(done + ran, st, {})
            last = done + ran

    try:
        if step is None:
            ckpt.save(0, state, {})
        if done >= spec.tasks:
            ckpt.close()
            return RunOutcome(run_dir, "already_finished", done, 0.0, 0.0)
        out = driver.run_chunks(trainer, state, spec.config, spec.tasks - done, spec.chunk,
                                collect=False, on_chunk=on_chunk,
                                should_stop=lambda: _agreed_stop(stop),
                                seed_groups=spec.seed_groups)
        now = done + out.tasks_done
        if stop.signum is not None and now < spec.tasks:
            if last != now:  # process 0 checkpoints where it stopped
                ckpt.save(now, state, {})
            ckpt.close()
            raise Interrupted(f"stopped with process 0 after {now}/{spec.tasks} tasks",
                              stop.signum)
        ckpt.close()
    except BaseException:
        ckpt.close(quiet=True)
        raise
    return RunOutcome(run_dir, "finished", spec.tasks, out.run_s, out.compile_s)


def _execute(run_dir, spec, trainer, *, fresh, quiet, stop, step, label, plot,
             sync: Optional[StartSync] = None) -> RunOutcome:
    sync = sync or StartSync()
    try:
        s = (_fresh(run_dir, spec, trainer, sync) if fresh else
             _resumed(run_dir, spec, trainer, step, quiet, label, sync))
    except OSError as e:
        if is_disk_full(e):
            raise _disk_full(run_dir, spec, e) from None
        raise
    return _PrimaryRun(run_dir, spec, trainer, s, quiet=quiet, stop=stop, label=label,
                       plot=plot).run()


class _PrimaryRun:
    """Process 0's side of one run session from where `_Session` stands to `spec.tasks`: the
    driver's hooks (compile, before and after each chunk) as methods over one state, and the
    files it writes (chunks, checkpoints, progress.json, summary.json, plots)."""

    def __init__(self, run_dir: str, spec: RunSpec, trainer, session: _Session, *,
                 quiet: bool, stop: StopFlag, label: str, plot: bool):
        self.run_dir, self.spec, self.trainer, self.s = run_dir, spec, trainer, session
        self.quiet, self.stop, self.label, self.plot = quiet, stop, label, plot
        self.identity, self.ident_hash = spec.identity(), spec.identity_hash()
        self.last_ckpt = session.done  # the task of the last checkpoint started
        self.start = session.done  # where this session's driver call begins
        self.bar = None  # the progress bar, opened once compiling is done
        self.tracker = None

    # --- files

    def ckpt_meta(self) -> dict:
        s = self.s
        return {"identity": self.identity, "identity_hash": self.ident_hash,
                "config": self.spec.to_dict(), "metrics_files": dict(s.digests),
                "totals": dict(s.totals), "saved_at": time.time()}

    def save(self, step: int) -> None:
        """Starts the checkpoint at `step`; a failed write (disk full, ...) is a one-line error
        that names the path and the checkpoint still intact."""
        try:
            self.s.ckpt.save(step, self.s.state, self.ckpt_meta())
        except Exception as e:  # orbax raises many kinds
            if is_disk_full(e):  # this save's own failure (an earlier async one: `close`)
                self.s.ckpt.close(quiet=True)
                raise _disk_full(self.run_dir, self.spec, e, self.write_progress,
                                 what=f"the checkpoint at task {step}") from None
            raise _fail_checkpoint(self.run_dir, step, e) from None

    def close(self) -> None:
        try:
            self.s.ckpt.close()  # waits for the async saves
        except Exception as e:
            if is_disk_full(e):
                raise
            raise _fail_checkpoint(self.run_dir, self.s.done, e) from None

    def write_progress(self, status: str, **extra) -> None:
        s = self.s
        s.progress.update(status=status, tasks_done=s.done, updated_at=time.time(),
                          pid=os.getpid(), host=socket.gethostname(), **s.totals, **extra)
        rundir.write_progress(self.run_dir, s.progress)

    def write_summary(self) -> None:
        s = self.s
        wall = s.totals["run_s"] + s.totals["compile_s"]
        rundir.write_summary(self.run_dir, self.spec.config, wall, s.totals["compile_s"],
                             _summary_extra(self.spec, s.diverged), drop_seeds=sorted(s.diverged))

    def outcome(self, status: str) -> RunOutcome:
        s = self.s
        return RunOutcome(self.run_dir, status, s.done, s.totals["run_s"], s.totals["compile_s"])

    # --- the driver's hooks

    def on_compile(self, k: int, dt: float) -> None:
        import jax

        self.s.totals["compile_s"] += dt
        cache = jax.config.jax_compilation_cache_dir
        say(self.quiet, f"{self.label}: compiled run_chunk for {k} tasks in {dt:.1f} s"
                        + (f" (persistent cache {cache})" if cache else " (no persistent cache)"))

    def before_chunk(self) -> bool:
        """The driver's should_stop: opens the progress bar once compiling is done, and stops
        on a signal."""
        if self.bar is None:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=self.spec.tasks, initial=self.start, desc=self.label,
                            unit="task", disable=self.quiet, dynamic_ncols=True,
                            file=sys.stderr, smoothing=0.3)
        return _agreed_stop(self.stop)

    def on_chunk(self, state, ran: int, m: dict, dt: float) -> None:
        """Writes the chunk; tells the other processes whether to checkpoint now
        (`_verdict`), or to stop if this raises."""
        told = []  # the verdict, once sent
        try:
            self.record_chunk(state, ran, m, dt, told)
        except BaseException:
            if not told:
                _verdict(ABORT)
            raise

    def record_chunk(self, state, ran: int, m: dict, dt: float, told: list) -> None:
        s, spec, run_dir = self.s, self.spec, self.run_dir
        a, b = s.done, self.start + ran
        newly = diverged_seeds(m, a, s.diverged)
        # Every seed's metrics are kept, the diverged ones' too: the `finite` flag marks their
        # tasks from the divergence on.
        name, digest = rundir.write_chunk(run_dir, a, b, m)
        s.digests[name] = digest
        healthy = _healthy(m, {**s.diverged, **newly})
        stats = _chunk_stats(m, dt, healthy)
        s.totals["run_s"] += dt
        s.totals["env_steps"] += stats["env_steps"]
        s.done = b
        extra = {"last_chunk": dict(stats, start=a, end=b)}
        meta_stats = _last_meta(m, a, healthy)
        if meta_stats:
            extra["last_meta"] = meta_stats
        if newly:
            msg = _diverge_message(state, newly, self.last_ckpt,
                                   len(s.diverged) + len(newly) < spec.seeds)
            s.diverged.update(newly)
            if spec.on_diverge == "stop" or len(s.diverged) == spec.seeds:
                # No checkpoint of the non-finite state: the last one holds finite numbers.
                self.write_progress("diverged", message=msg, **extra, **_diverged_extra(s))
                raise Diverged(f"{run_dir}: {msg}")
            # Printed under --quiet too: the run's data changed meaning.
            say(False, f"pblrl: warning: {self.label}: {msg.split('; the last')[0]}; "
                       "on_diverge=continue: marked diverged, the other seeds go on")
        s.state = state
        extra.update(_diverged_extra(s))
        now = b - self.last_ckpt >= spec.checkpoint_every or b == spec.tasks
        told.append(_verdict(SAVE if now else GO))
        if now:
            self.save(b)
            self.last_ckpt = b
        self.write_progress("running", **extra)
        if self.tracker is not None:
            self.tracker.log_chunk(a, m, stats)
        self.bar.set_postfix_str(f"ret={stats['mean_return']:.1f}, "
                                 f"steps/s={stats['env_steps_per_s']:.3g}", refresh=False)
        self.bar.update(b - a)

    # --- the session

    def run(self) -> RunOutcome:
        s, spec = self.s, self.spec
        try:
            s.progress["sessions"] = int(s.progress.get("sessions", 0)) + 1
            self.write_progress("running")
            if spec.logger:
                from pblrl_jax.runs.tracking import Tracker

                self.tracker = Tracker(spec.logger, rundir.RunPaths(self.run_dir).tracking,
                                       s.done, name=os.path.basename(os.path.abspath(self.run_dir)),
                                       config=spec.to_dict())
            if s.fresh:
                self.save(0)
            if s.done >= spec.tasks:
                return self.already_finished()
            self.loop()
            if self.stop.signum is not None and s.done < spec.tasks:
                self.interrupted()
            self.close()
            self.write_progress("finished")
            self.write_summary()
            if self.plot:
                _plot(self.quiet, self.label, self.run_dir)
            return self.outcome("finished")
        except BaseException as e:
            s.ckpt.close(quiet=True)  # release orbax threads: no noise after the error message
            if isinstance(e, Exception) and not isinstance(e, PblrlError) and is_disk_full(e):
                raise _disk_full(self.run_dir, spec, e, self.write_progress) from None
            if isinstance(e, KeyboardInterrupt):  # a second signal: not "killed?" in `info`
                try:
                    name = signal.Signals(getattr(e, "signum", signal.SIGINT)).name
                    self.write_progress("aborted", message=f"aborted by a second {name}")
                except Exception:
                    pass
            raise
        finally:
            if self.tracker is not None:
                self.tracker.close()

    def loop(self) -> None:
        s, spec = self.s, self.spec
        try:
            driver.run_chunks(self.trainer, s.state, spec.config, spec.tasks - s.done,
                              spec.chunk, collect=False, on_compile=self.on_compile,
                              on_chunk=self.on_chunk, should_stop=self.before_chunk,
                              seed_groups=spec.seed_groups)
        finally:
            if self.bar is not None:
                self.bar.close()

    def already_finished(self) -> RunOutcome:
        self.close()
        self.write_progress("finished")
        say(self.quiet, f"{self.label}: already finished ({self.s.done}/{self.spec.tasks} "
                        "tasks)")
        # Killed after its final checkpoint: the summary and plots may be missing.
        self.write_summary()
        if self.plot and not os.path.isfile(rundir.RunPaths(self.run_dir).returns_plot):
            _plot(self.quiet, self.label, self.run_dir)
        return self.outcome("already_finished")

    def interrupted(self) -> None:
        s = self.s
        if self.last_ckpt != s.done:
            self.save(s.done)
        self.close()
        name = signal.Signals(self.stop.signum).name
        self.write_progress("interrupted", message=f"stopped by {name}")
        self.write_summary()
        raise Interrupted(
            f"{self.label}: stopped by {name} after {s.done}/{self.spec.tasks} tasks; checkpoint "
            f"saved at task {s.done}. Continue with: pblrl resume {self.run_dir}",
            self.stop.signum)


def _on_disk(run_dir: str) -> list[int]:
    """The checkpoints complete on disk (never the runner's memory of the saves it started)."""
    from pblrl_jax.runs.checkpoint import committed_steps

    return committed_steps(rundir.RunPaths(run_dir).checkpoints)


def _fail_checkpoint(run_dir: str, step: int, e: BaseException) -> CheckpointError:
    from pblrl_jax.runs.checkpoint import short_error

    steps = [k for k in _on_disk(run_dir) if k != step]
    intact = (f"the latest checkpoint on disk is at task {steps[-1]}" if steps
              else "no checkpoint is on disk")
    return CheckpointError(
        f"{rundir.RunPaths(run_dir).checkpoints}: writing the checkpoint at task {step} failed "
        f"({short_error(e)}); {intact}: fix the cause and `pblrl resume {run_dir}`")


def _failed_write(run_dir: str, e: BaseException) -> str:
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


def _disk_full(run_dir: str, spec: RunSpec, e: BaseException, write_progress=None,
               what: Optional[str] = None):
    """The one line of a write that failed for lack of space, true to the disk: the partial
    checkpoint is removed (orbax's temporary, freeing its space), the checkpoints complete on
    disk are listed, and progress.json records "failed: disk full" if it can still be
    written."""
    from pblrl_jax.runs.checkpoint import remove_partial
    from pblrl_jax.runs.errors import DiskFull

    remove_partial(rundir.RunPaths(run_dir).checkpoints)
    steps = _on_disk(run_dir)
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
    msg = f"{run_dir}: disk full writing {what or _failed_write(run_dir, e)}; {where}"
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


def _healthy(m: dict, diverged: dict):
    """bool[S]: the seeds not diverged; None (all seeds) when every seed diverged."""
    import numpy as np

    n = next(iter(m.values())).shape[0]
    ok = np.array([i not in diverged for i in range(n)])
    return ok if ok.any() else None  # all diverged: the statistics of all, for the record


def _diverge_message(state, newly: dict, last_ckpt: int, others: bool) -> str:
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


def _diverged_extra(s) -> dict:
    """progress.json's record of the diverged seeds ({seed: first non-finite task})."""
    if not s.diverged:
        return {}
    return {"diverged_seeds": {str(k): v for k, v in sorted(s.diverged.items())}}


def _summary_extra(spec: RunSpec, diverged: Optional[dict] = None) -> dict:
    out = {"tasks_planned": spec.tasks, "identity_hash": spec.identity_hash()}
    if diverged:
        out["diverged_seeds"] = {str(k): v for k, v in sorted(diverged.items())}
    return out


def _plot(quiet: bool, label: str, run_or_group: str) -> None:
    """DIR/plots/returns.png (and _bounds) of a run or a group."""
    try:
        from pblrl_jax.viz import plotting

        written = plotting.plot_dirs([run_or_group])
    except Exception as e:  # plots are a convenience: never fail a finished run on them
        if is_disk_full(e):  # ... unless the disk is full: then nothing else will be written
            if isinstance(e, OSError) and not e.filename:
                e.filename = os.path.join(run_or_group, rundir.PLOTS_DIR)
            raise
        say(quiet, f"{label}: plotting failed: {e}")
        return
    say(quiet, f"{label}: plots: {', '.join(written)}")


def _chunk_stats(m: dict, dt: float, healthy=None) -> dict:
    """The chunk's mean return and cost over the `healthy` seeds (bool[S]; all by default),
    its env steps over all of them (they were all taken)."""
    import numpy as np

    from pblrl_jax.core.metrics import task_returns

    steps = int(np.sum(m["steps"])) if "steps" in m else 0
    if healthy is not None:
        m = {k: v[healthy] for k, v in m.items()}
    ret = task_returns(m)
    out = {"mean_return": float(ret.mean()), "env_steps": steps,
           "env_steps_per_s": steps / max(dt, 1e-9), "tasks_per_s": ret.shape[1] / max(dt, 1e-9)}
    if "cost" in m:
        out["mean_cost"] = float(np.mean(m["cost"]))
    return out


def _last_meta(m: dict, offset: int, healthy=None) -> Optional[dict]:
    import numpy as np

    from pblrl_jax.core.metrics import META_KEYS, last_meta_index

    if healthy is not None:
        m = {k: v[healthy] for k, v in m.items()}
    if "is_meta" not in m or not np.all(np.any(m["is_meta"], axis=1)):
        return None
    j = last_meta_index(m["is_meta"])
    rows = np.arange(j.shape[0])
    out = {"task": offset + int(j.max()) + 1}
    for k in META_KEYS + (("window_n",) if "window_n" in m else ()):
        # Methods without a bound (MAML) record NaN there: leave the key out, not a NaN.
        if k in m and not np.all(np.isnan(m[k][rows, j])):
            out[k] = float(np.nanmean(m[k][rows, j]))
    return out


# ----------------------------------------------------------------------------------------------
# Experiments: one run, or a group of runs (a method list or a sweep)


def start(config_path: str, out: Optional[str] = None, overrides=(),
          settings: Optional[dict] = None, overwrite: bool = False, quiet: bool = False,
          plot: bool = True, resume_if_exists: bool = False) -> list[RunOutcome]:
    """`pblrl run`: validates the whole experiment, then runs each of its runs in turn.

    `resume_if_exists`: when `out` already holds this experiment's run (or group), continue it
    as `pblrl resume` does instead of refusing; a different experiment there is refused
    (`check_same_experiment`). For requeued jobs: the same command starts or continues."""
    if resume_if_exists and overwrite:
        raise ConfigError("--resume-if-exists continues a run and --overwrite replaces it: "
                          "give one of them")
    exp = yaml_config.load(config_path, overrides, settings)
    out_dir = out or rundir.default_out(config_path)
    if resume_if_exists and _holds_a_run(out_dir):
        check_same_experiment(out_dir, exp, quiet)
        say(quiet, f"{out_dir}: continuing the run there (--resume-if-exists)")
        return resume(out_dir, quiet=quiet, plot=plot)
    # Fail before anything runs, or anything in `out` is replaced, when a method cannot be
    # built or the runs cannot fit in memory or on disk.
    runs = [(spec, make_trainer(spec), None) for spec in exp.runs]
    warn_no_meta_update(exp.runs, quiet)
    out = out or rundir.default_out(config_path)

    def prepare() -> None:
        footprint.check(runs, out)
        rundir.prepare_out(out, overwrite)
        if exp.grouped:
            rundir.write_experiment(out, exp.doc, header=(
                f"Experiment from {config_path}" + (f" with --set {' '.join(overrides)}"
                                                    if overrides else "")
                + f".\nRuns: {', '.join(s.name for s in exp.runs)}; `pblrl resume` continues "
                  "them."))

    primary_does(prepare, f"to prepare {out}")
    del runs
    return _run_all(out, exp, quiet=quiet, plot=plot, resume=False)


def _holds_a_run(path: str) -> bool:
    """Whether `path` holds a run or group pblrl wrote (begun, stopped or finished)."""
    return rundir.is_run_dir(path) or rundir.is_group_dir(path) or rundir.never_started(path)


def stored_runs(path: str) -> dict:
    """{run name: RunSpec} of the run (name "") or group stored at `path`."""
    if rundir.is_group_dir(path):
        return {spec.name: spec for spec in rundir.read_experiment(path).runs}
    return {"": rundir.read_spec(path)}


def check_same_experiment(path: str, exp: Experiment, quiet: bool = False) -> None:
    """Refuses (ConfigError, one line) when `path` holds another experiment than `exp`: other
    runs, or a run whose identity differs. A seed_groups that `exp` resolved from auto (the
    default) is not compared: it depends on the machine, and the stored run keeps its own.
    Settings that do not change results (tasks, chunk, ...) come from the stored run; a
    difference is said once."""
    stored = stored_runs(path)
    names = [spec.name for spec in exp.runs] if exp.grouped else [""]
    if sorted(stored) != sorted(names):
        def what(ns):
            return "one run" if ns == [""] else "runs " + ", ".join(sorted(ns))

        raise ConfigError(f"{path} holds another experiment ({what(list(stored))} there, "
                          f"{what(names)} in this command): give another --out, or "
                          "--overwrite to replace it")
    auto = str(exp.doc.get("seed_groups", runformat.RUN_DEFAULTS["seed_groups"])) == "auto"
    noted = []
    for spec in exp.runs:
        old = stored[spec.name if exp.grouped else ""]
        mine = dataclasses.replace(spec, seed_groups=old.seed_groups) if auto else spec
        diffs = runformat.diff_identity(old.identity(), mine.identity())
        if diffs:
            where = f"{path}/{spec.name}" if spec.name else path
            lines = "; ".join(f"{k}: {a!r} (run directory) -> {b!r} (this command)"
                              for k, a, b in diffs)
            raise ConfigError(f"{where} holds a run of another config: {lines}. Give another "
                              "--out, or --overwrite to replace it")
        for key in ("tasks", "chunk", "checkpoint_every", "keep"):
            if getattr(old, key) != getattr(spec, key) and key not in noted:
                noted.append(key)
    if noted:
        say(quiet, f"{path}: keeping the run directory's {', '.join(noted)} (this command's "
                   "differ; edit its config.yaml to change them)")


def warn_no_meta_update(specs, quiet: bool) -> None:
    from pblrl_jax.core.methods import uses_window

    for spec in specs:
        cfg = spec.config
        if uses_window(cfg.method) and spec.tasks < cfg.N:
            say(quiet, f"pblrl: warning: {spec.name or 'the run'}: tasks={spec.tasks} < N={cfg.N}: "
                       "no meta update will happen (nothing is learned across tasks)")


def _run_all(out: str, exp: Experiment, *, quiet: bool, plot: bool, resume: bool,
             step: Optional[int] = None, repair: bool = False) -> list[RunOutcome]:
    kw = dict(quiet=quiet, plot=plot, resume=resume, step=step, repair=repair)
    if exp.grouped and devices.is_primary():
        with rundir.RunLock(out):
            return _run_group(out, exp, **kw)
    return _run_group(out, exp, **kw)


def _run_group(out: str, exp: Experiment, *, quiet: bool, plot: bool, resume: bool,
               step: Optional[int] = None, repair: bool = False) -> list[RunOutcome]:
    outcomes = []
    with StopFlag(quiet) as stop:
        for i, spec in enumerate(exp.runs):
            run_dir = os.path.join(out, spec.name) if exp.grouped else out
            label = spec.name or os.path.basename(os.path.normpath(out))
            if exp.grouped:
                label = f"[{i + 1}/{len(exp.runs)}] {label}"
            if resume and (rundir.is_run_dir(run_dir) or rundir.never_started(run_dir)):
                prog = rundir.read_progress(run_dir) if rundir.is_run_dir(run_dir) else {}
                if (prog.get("status") == "finished" and prog.get("tasks_done") == spec.tasks
                        and rundir.read_summary(run_dir) is not None and step is None
                        and not (repair and rundir.first_damaged_task(run_dir) is not None)):
                    rundir.check_metrics(run_dir)  # damaged: refused, with --repair's hint
                    say(quiet, f"{label}: already finished ({spec.tasks} tasks)")
                    continue
                outcomes.append(execute(run_dir, rundir.read_spec(run_dir), fresh=False,
                                        quiet=quiet, stop=stop, step=step, label=label,
                                        plot=plot, repair=repair))
            else:
                if resume and os.path.isdir(run_dir) and set(os.listdir(run_dir)) - {
                        rundir.LOCK_FILE}:  # a lone .lock: killed before it wrote anything
                    raise RunDirError(f"{run_dir} exists but is not a pblrl run directory")
                say(quiet, f"{label}: {describe(spec)}")
                outcomes.append(execute(run_dir, spec, fresh=True, quiet=quiet, stop=stop,
                                        label=label, plot=plot))
            if stop.signum is not None and i + 1 < len(exp.runs):
                raise Interrupted(
                    f"stopped by {signal.Signals(stop.signum).name} after run {i + 1}/"
                    f"{len(exp.runs)}; continue with: pblrl resume {out}", stop.signum)
    if exp.grouped and plot and outcomes and devices.is_primary():
        _plot(quiet, out, out)
    return outcomes


def resume(path: str, quiet: bool = False, step: Optional[int] = None,
           plot: bool = True, repair: bool = False, logger=None) -> list[RunOutcome]:
    """`pblrl resume`: continues a run (or every unfinished run of a group) from its checkpoint;
    `repair`: first recomputes damaged, missing or doubled metrics chunks (`repair_step`);
    `logger` (names, `tracking.LOGGERS`) replaces the stored config's for this session."""
    from pblrl_jax.runs.tracking import check_loggers

    if not os.path.isdir(path):
        raise RunDirError(f"{path}: no such run directory")
    if step is not None and repair:
        raise ConfigError("--step and --repair exclude each other (--repair picks the "
                          "checkpoint before the damage)")
    loggers = None if logger is None else check_loggers(logger, "--logger")

    def watched(exp: Experiment) -> Experiment:
        if loggers is None:
            return exp
        return dataclasses.replace(exp, runs=tuple(dataclasses.replace(r, logger=loggers)
                                                   for r in exp.runs))

    if rundir.is_group_dir(path):
        if step is not None:
            raise RunDirError("--step applies to one run: give that run's directory")
        return _run_all(path, watched(rundir.read_experiment(path)), quiet=quiet, plot=plot,
                        resume=True, repair=repair)
    if not rundir.is_run_dir(path) and not rundir.never_started(path):
        raise RunDirError(f"{path} is not a pblrl run directory (no {rundir.CONFIG_FILE} and "
                          f"{rundir.PROGRESS_FILE}, no {rundir.EXPERIMENT_FILE})")
    exp = Experiment(source=path, doc={}, runs=(rundir.read_spec(path),), grouped=False)
    return _run_all(path, watched(exp), quiet=quiet, plot=plot, resume=True, step=step,
                    repair=repair)


def load_checkpoint(run_dir: str, step: Optional[int] = None):
    """(RunSpec, Trainer, LoopState, tasks_done) of a run's checkpoint (default latest), for
    tools that read a run (certify)."""
    if not rundir.is_run_dir(run_dir):
        raise RunDirError(f"{run_dir} is not a pblrl run directory (no config.yaml/progress.json)")
    spec = rundir.read_spec(run_dir)
    if not os.path.isdir(rundir.RunPaths(run_dir).checkpoints):
        raise CheckpointError(f"{run_dir} has no checkpoints/ (a sweep point, a saved API run, "
                              "or a run stopped before its first checkpoint): nothing to restore")
    trainer = make_trainer(spec)
    state, meta, ckpt = restore(run_dir, spec, trainer, step)
    ckpt.close(quiet=True)
    return spec, trainer, state, int(meta["tasks_done"])
