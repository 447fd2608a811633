"""An experiment's runs, one after another: one run, or a group (a `method:` list or a
`sweep:`), started (`run_experiment`, `pblrl run`) or continued (`resume`), each run through
`session.execute`; a group's directory locked while it runs; a stored experiment compared with
the command's before it is continued (`check_same_experiment`)."""

from __future__ import annotations

import dataclasses
import os
import signal
from typing import Callable, Optional

from pblrl_jax.runs import devices, footprint, metrics_store, rundir, runformat, session, start
from pblrl_jax.runs import experiment_file as yaml_config
from pblrl_jax.runs.distributed import primary_does, say
from pblrl_jax.runs.errors import ConfigError, Interrupted, RunDirError
from pblrl_jax.runs.experiment_file import Experiment
from pblrl_jax.runs.runformat import RunSpec
from pblrl_jax.runs.session import RunOutcome, StopFlag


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

def run_experiment(config_path: str, out: Optional[str] = None, overrides=(),
          settings: Optional[dict] = None, overwrite: bool = False, quiet: bool = False,
          plot: Optional[Callable[[str, str], None]] = None, resume_if_exists: bool = False) -> list[RunOutcome]:
    """`pblrl run`: validates the whole experiment, then runs each of its runs in turn.

    `resume_if_exists`: when `out` already holds this experiment's run (or group), continue it
    as `pblrl resume` does instead of refusing; a different experiment there is refused
    (`check_same_experiment`). For requeued jobs: the same command starts or continues."""
    if resume_if_exists and overwrite:
        raise ConfigError("--resume-if-exists continues a run and --overwrite replaces it: "
                          "give one of them")
    exp = yaml_config.load(config_path, overrides, settings)
    for note in exp.notes:  # a batching choice fitted to the command line's values
        say(quiet, f"pblrl: note: {note}")
    out_dir = out or rundir.default_out(config_path)
    if resume_if_exists and _holds_a_run(out_dir):
        check_same_experiment(out_dir, exp, quiet)
        say(quiet, f"{out_dir}: continuing the run there (--resume-if-exists)")
        return resume(out_dir, quiet=quiet, plot=plot)
    # Fail before anything runs, or anything in `out` is replaced, when a method cannot be
    # built or the runs cannot fit in memory or on disk.
    runs = [(spec, start.make_trainer(spec), None) for spec in exp.runs]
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

def _run_all(out: str, exp: Experiment, *, quiet: bool, plot: Optional[Callable[[str, str], None]], resume: bool,
             step: Optional[int] = None, repair: bool = False) -> list[RunOutcome]:
    kw = dict(quiet=quiet, plot=plot, resume=resume, step=step, repair=repair)
    if exp.grouped and devices.is_primary():
        with rundir.RunLock(out):
            return _run_group(out, exp, **kw)
    return _run_group(out, exp, **kw)

def _run_group(out: str, exp: Experiment, *, quiet: bool, plot: Optional[Callable[[str, str], None]], resume: bool,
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
                        and metrics_store.read_summary(run_dir) is not None and step is None
                        and not (repair and metrics_store.first_damaged_task(run_dir) is not None)):
                    metrics_store.check_metrics(run_dir)  # damaged: refused, with --repair's hint
                    rundir.check_config(run_dir)  # edited: refused, naming the keys
                    say(quiet, f"{label}: already finished ({spec.tasks} tasks)")
                    continue
                outcomes.append(session.execute(run_dir, rundir.read_spec(run_dir), fresh=False,
                                        quiet=quiet, stop=stop, step=step, label=label,
                                        plot=plot, repair=repair))
            else:
                if resume and os.path.isdir(run_dir) and set(os.listdir(run_dir)) - {
                        rundir.LOCK_FILE}:  # a lone .lock: killed before it wrote anything
                    raise RunDirError(f"{run_dir} exists but is not a pblrl run directory")
                say(quiet, f"{label}: {describe(spec)}")
                outcomes.append(session.execute(run_dir, spec, fresh=True, quiet=quiet, stop=stop,
                                        label=label, plot=plot))
            if stop.signum is not None and i + 1 < len(exp.runs):
                raise Interrupted(
                    f"stopped by {signal.Signals(stop.signum).name} after run {i + 1}/"
                    f"{len(exp.runs)}; continue with: pblrl resume {out}", stop.signum)
    if exp.grouped and plot and outcomes and devices.is_primary():
        plot(out, out)
    return outcomes

def resume(path: str, quiet: bool = False, step: Optional[int] = None,
           plot: Optional[Callable[[str, str], None]] = None, repair: bool = False, logger=None) -> list[RunOutcome]:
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
