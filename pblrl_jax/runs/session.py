"""One run's session, from where `start.Start` stands to `spec.tasks`: the chunk driver's hooks
on process 0 (`PrimaryRun`: metrics chunks, checkpoints, progress.json, summary.json, the
progress bar, tracking), the other processes' side (`follow`), and SIGINT/SIGTERM as a stop
after the current chunk (`StopFlag`). Task t's randomness is fold_in(seed key, t), so a resumed
run's metrics are bit-identical to an uninterrupted one."""

from __future__ import annotations

import dataclasses
import os
import shutil
import signal
import socket
import sys
import threading
import time
from typing import Callable, Optional

from pblrl_jax.core.metrics import chunk_stats, last_meta
from pblrl_jax.runs import console, devices, distributed, driver, faults, footprint, metrics_store, rundir, start
from pblrl_jax.runs.distributed import ABORT, GO, SAVE, StartSync, say
from pblrl_jax.runs.errors import ConfigError, Diverged, Interrupted, PblrlError, RunDirError, is_disk_full
from pblrl_jax.runs.runformat import RunSpec


class Abort(KeyboardInterrupt):
    """A second SIGINT/SIGTERM: stop at once; the exit status is 128 + `signum` (130 / 143)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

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

@dataclasses.dataclass
class RunOutcome:
    run_dir: str
    status: str  # finished | already_finished
    tasks_done: int
    run_s: float
    compile_s: float

def execute(run_dir: str, spec: RunSpec, *, fresh: bool, quiet: bool = False,
            stop: Optional[StopFlag] = None, step: Optional[int] = None, label: str = "",
            plot: Optional[Callable[[str, str], None]] = None, repair: bool = False) -> RunOutcome:
    """Runs (fresh=True) or resumes one run in `run_dir` up to `spec.tasks` tasks, holding the
    directory's lock throughout; `plot(label, run_dir)`, if given, draws its figures at the end.
    `repair`: resume from the last checkpoint at or before the
    first damaged metrics chunk (`start.repair_step`), recomputing every chunk from there."""
    stop = stop or StopFlag(quiet)
    label = label or os.path.basename(os.path.normpath(run_dir))
    spec = spec.resolved()  # seed_groups: auto is resolved here, when the run starts
    trainer = start.make_trainer(spec)
    if devices.multi_process():
        if spec.seed_groups != 1:
            raise ConfigError(f"{label}: seed_groups={spec.seed_groups}: a run on several "
                              "processes runs its seeds as one group (seed_groups 1)")
        if repair:
            raise ConfigError(f"{label}: --repair runs on one process (it rewrites the run "
                              "directory): repair first, then resume with --distributed")
        if not devices.is_primary():
            return follow(run_dir, spec, trainer, stop)
    sync = StartSync()
    try:
        if not fresh:  # `pblrl run` checked its runs before preparing the directory
            done = rundir.read_progress(run_dir).get("tasks_done") if rundir.is_run_dir(
                run_dir) else 0
            footprint.check([(spec, trainer, spec.tasks - int(done or 0))], run_dir, label)
        os.makedirs(run_dir, exist_ok=True)
        with rundir.RunLock(run_dir):
            if repair:
                fresh, step = start.repair_step(run_dir, quiet, label)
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

def follow(run_dir: str, spec: RunSpec, trainer, stop: StopFlag) -> RunOutcome:
    """A process other than 0 of a multi-process run: it writes no file of the run directory
    but its own shards of each checkpoint; it runs its share of the seeds in step with process
    0 (the same driver calls and checkpoints, so the same collectives), saving when process 0
    says so (`distributed.verdict`)."""
    done, step = StartSync.receive()
    state, _, ckpt = start.shared_start(run_dir, spec, trainer, step)
    last = done  # the last checkpoint, as process 0 counts it

    def on_chunk(st, ran: int, m: dict, dt: float) -> None:
        nonlocal state, last
        state = st
        code = distributed.verdict()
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
                                should_stop=lambda: distributed.agreed_stop(stop),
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
        s = (start.fresh(run_dir, spec, trainer, sync) if fresh else
             start.resumed(run_dir, spec, trainer, step, quiet, label, sync))
    except OSError as e:
        if is_disk_full(e):
            raise faults.disk_full(run_dir, spec, e) from None
        raise
    return PrimaryRun(run_dir, spec, trainer, s, quiet=quiet, stop=stop, label=label,
                       plot=plot).run()

class PrimaryRun:
    """Process 0's side of one run session from where `start.Start` stands to `spec.tasks`: the
    driver's hooks (compile, before and after each chunk) as methods over one state, and the
    files it writes (chunks, checkpoints, progress.json, summary.json, plots)."""

    def __init__(self, run_dir: str, spec: RunSpec, trainer, session: start.Start, *,
                 quiet: bool, stop: StopFlag, label: str, plot: Optional[Callable[[str, str], None]]):
        self.run_dir, self.spec, self.trainer, self.s = run_dir, spec, trainer, session
        self.quiet, self.stop, self.label, self.plot = quiet, stop, label, plot
        self.identity, self.ident_hash = spec.identity(), spec.identity_hash()
        self.last_ckpt = session.done  # the task of the last checkpoint started
        self.start = session.done  # where this session's driver call begins
        self.bar = None  # the progress bar, opened once compiling is done
        self.ticker = console.Ticker(quiet or not devices.is_primary())  # while it compiles
        self.compiling: list = []  # chunk lengths still to compile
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
                raise faults.disk_full(self.run_dir, self.spec, e, self.write_progress,
                                 what=f"the checkpoint at task {step}") from None
            raise faults.fail_checkpoint(self.run_dir, step, e) from None

    def close(self) -> None:
        try:
            self.s.ckpt.close()  # waits for the async saves
        except Exception as e:
            if is_disk_full(e):
                raise
            raise faults.fail_checkpoint(self.run_dir, self.s.done, e) from None

    def write_progress(self, status: str, **extra) -> None:
        s = self.s
        s.progress.update(status=status, tasks_done=s.done, updated_at=time.time(),
                          pid=os.getpid(), host=socket.gethostname(), **s.totals, **extra)
        rundir.write_progress(self.run_dir, s.progress)

    def write_summary(self) -> None:
        s = self.s
        wall = s.totals["run_s"] + s.totals["compile_s"]
        metrics_store.write_summary(self.run_dir, self.spec.config, wall, s.totals["compile_s"],
                             _summary_extra(self.spec, s.diverged), drop_seeds=sorted(s.diverged))

    def outcome(self, status: str) -> RunOutcome:
        s = self.s
        return RunOutcome(self.run_dir, status, s.done, s.totals["run_s"], s.totals["compile_s"])

    # --- the driver's hooks

    def on_compile(self, k: int, dt: float) -> None:
        import jax

        self.s.totals["compile_s"] += dt
        cache = jax.config.jax_compilation_cache_dir
        line = (f"{self.label}: compiled run_chunk for {k} tasks in {dt:.1f} s"
                + (f" (persistent cache {cache})" if cache else " (no persistent cache)"))
        self.ticker.done(line)  # the ticking line replaced by this one (said on process 0)
        if self.compiling:
            self.ticker.start(f"{self.label}: compiling run_chunk for {self.compiling.pop(0)} "
                              "tasks")

    def before_chunk(self) -> bool:
        """The driver's should_stop: opens the progress bar once compiling is done, and stops
        on a signal."""
        if self.bar is None:
            from tqdm.auto import tqdm

            self.ticker.done()
            self.bar = tqdm(total=self.spec.tasks, initial=self.start, desc=self.label,
                            unit="task", disable=self.quiet, dynamic_ncols=True,
                            file=sys.stderr, smoothing=0.3)
        return distributed.agreed_stop(self.stop)

    def on_chunk(self, state, ran: int, m: dict, dt: float) -> None:
        """Writes the chunk; tells the other processes whether to checkpoint now
        (`distributed.verdict`), or to stop if this raises."""
        told = []  # the verdict, once sent
        try:
            self.record_chunk(state, ran, m, dt, told)
        except BaseException:
            if not told:
                distributed.verdict(ABORT)
            raise

    def record_chunk(self, state, ran: int, m: dict, dt: float, told: list) -> None:
        s, spec, run_dir = self.s, self.spec, self.run_dir
        a, b = s.done, self.start + ran
        newly = faults.diverged_seeds(m, a, s.diverged)
        # Every seed's metrics are kept, the diverged ones' too: the `finite` flag marks their
        # tasks from the divergence on.
        name, digest = metrics_store.write_chunk(run_dir, a, b, m)
        s.digests[name] = digest
        healthy = faults.healthy(m, {**s.diverged, **newly})
        stats = chunk_stats(m, dt, healthy)
        s.totals["run_s"] += dt
        s.totals["env_steps"] += stats["env_steps"]
        s.done = b
        extra = {"last_chunk": dict(stats, start=a, end=b)}
        meta_stats = last_meta(m, a, healthy)
        if meta_stats:
            extra["last_meta"] = meta_stats
        if newly:
            msg = faults.diverge_message(state, newly, self.last_ckpt,
                                   len(s.diverged) + len(newly) < spec.seeds)
            s.diverged.update(newly)
            if spec.on_diverge == "stop" or len(s.diverged) == spec.seeds:
                # No checkpoint of the non-finite state: the last one holds finite numbers.
                self.write_progress("diverged", message=msg, **extra, **faults.diverged_extra(s))
                raise Diverged(f"{run_dir}: {msg}")
            # Printed under --quiet too: the run's data changed meaning.
            say(False, f"pblrl: warning: {self.label}: {msg.split('; the last')[0]}; "
                       "on_diverge=continue: marked diverged, the other seeds go on")
        s.state = state
        extra.update(faults.diverged_extra(s))
        now = b - self.last_ckpt >= spec.checkpoint_every or b == spec.tasks
        told.append(distributed.verdict(SAVE if now else GO))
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
                self.plot(self.label, self.run_dir)
            return self.outcome("finished")
        except BaseException as e:
            s.ckpt.close(quiet=True)  # release orbax threads: no noise after the error message
            if isinstance(e, Exception) and not isinstance(e, PblrlError) and is_disk_full(e):
                raise faults.disk_full(self.run_dir, spec, e, self.write_progress) from None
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
        # The chunk lengths the driver compiles, in its order: one ticking line while each does.
        self.compiling = sorted(set(driver.chunk_plan(spec.tasks - s.done, spec.chunk)),
                                reverse=True)
        self.ticker.start(f"{self.label}: compiling run_chunk for {self.compiling.pop(0)} tasks")
        try:
            driver.run_chunks(self.trainer, s.state, spec.config, spec.tasks - s.done,
                              spec.chunk, collect=False, on_compile=self.on_compile,
                              on_chunk=self.on_chunk, should_stop=self.before_chunk,
                              seed_groups=spec.seed_groups)
        finally:
            self.ticker.done()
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
            self.plot(self.label, self.run_dir)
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

def _summary_extra(spec: RunSpec, diverged: Optional[dict] = None) -> dict:
    out = {"tasks_planned": spec.tasks, "identity_hash": spec.identity_hash()}
    if diverged:
        out["diverged_seeds"] = {str(k): v for k, v in sorted(diverged.items())}
    return out
