"""The experiment runner behind `pblrl run / resume / info`: run directories, the chunk loop,
progress, checkpoints and signals.

A run directory holds:

    config.yaml                  the resolved run (every Config field + seeds, tasks, chunk,
                                 checkpoint_every, keep); `pblrl resume` reads it back
    progress.json                status, tasks done, timings, latest metrics (rewritten atomically)
    metrics/chunk_AAAAAAAA_BBBBBBBB.npz
                                 metrics of tasks [A, B) (arrays [S, B-A, ...], see
                                 experiment.METRIC_DOCS), one file per chunk, written atomically
    checkpoints/<tasks_done>/    orbax checkpoints (see checkpoint.py), the last `keep` kept
    summary.json                 experiment.summarize() of the whole run (when it stops)
    plots/returns.png, plots/bounds.png

A method list or a sweep makes a group directory: experiment.yaml (the experiment after
--set overrides) and one run directory per grid point (DIR/<method>/N=25, ...).

The loop drives `trainer.run_chunk` itself (as `experiment.run` does) so it can checkpoint
between chunks and stop on a signal. Task t's randomness is fold_in(seed key, t), so a resumed
run's metrics are bit-identical to an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import socket
import sys
import threading
import time
from typing import Callable, Optional

import numpy as np

from pblrl_jax import yaml_config
from pblrl_jax.errors import CheckpointError, ConfigError, Interrupted, RunDirError
from pblrl_jax.yaml_config import RunSpec

CACHE_ENV = "PBLRL_JAX_CACHE"
DEFAULT_CACHE_DIR = "~/.cache/pblrl-jax/jax"
_CACHE_OFF = ("", "0", "off", "none", "false", "no")

CONFIG_FILE = "config.yaml"
PROGRESS_FILE = "progress.json"
SUMMARY_FILE = "summary.json"
EXPERIMENT_FILE = "experiment.yaml"
METRICS_DIR = "metrics"
CHECKPOINT_DIR = "checkpoints"
PLOTS_DIR = "plots"


# ----------------------------------------------------------------------------------------------
# Compilation cache


def setup_compilation_cache(cache_dir: Optional[str] = None) -> Optional[str]:
    """Turns on JAX's persistent compilation cache; returns its directory (None when off).

    The directory is `cache_dir`, else $PBLRL_JAX_CACHE, else ~/.cache/pblrl-jax/jax; the
    value "off" (or "", "0", "none") switches the cache off.
    """
    import jax

    if cache_dir is None:
        cache_dir = os.environ.get(CACHE_ENV, DEFAULT_CACHE_DIR)
    if cache_dir.strip().lower() in _CACHE_OFF:
        return None
    path = os.path.abspath(os.path.expanduser(cache_dir))
    os.makedirs(path, exist_ok=True)
    if jax.config.jax_compilation_cache_dir not in (None, "", path):
        try:  # another directory was in use in this process: start over with the new one
            from jax._src import compilation_cache as _cc

            _cc.reset_cache()
        except Exception:  # pragma: no cover - private API
            pass
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return path


# ----------------------------------------------------------------------------------------------
# Run directories


@dataclasses.dataclass(frozen=True)
class RunPaths:
    root: str

    @property
    def config(self) -> str:
        return os.path.join(self.root, CONFIG_FILE)

    @property
    def progress(self) -> str:
        return os.path.join(self.root, PROGRESS_FILE)

    @property
    def summary(self) -> str:
        return os.path.join(self.root, SUMMARY_FILE)

    @property
    def metrics(self) -> str:
        return os.path.join(self.root, METRICS_DIR)

    @property
    def checkpoints(self) -> str:
        return os.path.join(self.root, CHECKPOINT_DIR)

    @property
    def plots(self) -> str:
        return os.path.join(self.root, PLOTS_DIR)


def is_run_dir(path: str) -> bool:
    return os.path.isfile(os.path.join(path, CONFIG_FILE)) and (
        os.path.isfile(os.path.join(path, PROGRESS_FILE)))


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
            if os.path.isdir(sub) and name not in (METRICS_DIR, CHECKPOINT_DIR, PLOTS_DIR):
                out.extend(find_runs(sub))
    return out


def _atomic_json(data: dict, path: str) -> None:
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2, default=_json_default)
        f.write("\n")
    os.replace(tmp, path)


def _json_default(x):
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


def read_progress(run_dir: str) -> dict:
    try:
        with open(os.path.join(run_dir, PROGRESS_FILE)) as f:
            return json.load(f)
    except (OSError, ValueError) as e:
        raise RunDirError(f"{run_dir}: cannot read {PROGRESS_FILE}: {e}") from None


def _chunk_name(start: int, end: int) -> str:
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


def load_metrics(run_dir: str) -> tuple[dict, int]:
    """(metrics concatenated over the contiguous chunks from task 0, tasks covered)."""
    chunks = list_chunks(run_dir)
    parts, end = [], 0
    for a, b, path in chunks:
        if a != end:
            break
        with np.load(path) as z:
            parts.append({k: z[k] for k in z.files})
        end = b
    if not parts:
        return {}, 0
    return {k: np.concatenate([p[k] for p in parts], axis=1) for k in parts[0]}, end


def _write_chunk(run_dir: str, start: int, end: int, metrics: dict) -> tuple[str, str]:
    from pblrl_jax.checkpoint import file_digest

    d = os.path.join(run_dir, METRICS_DIR)
    os.makedirs(d, exist_ok=True)
    name = _chunk_name(start, end)
    path = os.path.join(d, name)
    tmp = os.path.join(d, f".{name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        np.savez(f, **metrics)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return name, file_digest(path)


def _reconcile_metrics(run_dir: str, meta: dict, quiet: bool) -> dict:
    """Makes the metrics files match checkpoint `meta`: drops chunks past it, checks the rest."""
    from pblrl_jax.checkpoint import file_digest

    done = int(meta["tasks_done"])
    expected = dict(meta.get("metrics_files", {}))
    d = os.path.join(run_dir, METRICS_DIR)
    if os.path.isdir(d):
        for name in os.listdir(d):
            if name.startswith(".chunk_"):  # a write killed half-way
                os.remove(os.path.join(d, name))
    dropped = []
    for a, b, path in list_chunks(run_dir):
        if b > done:
            os.remove(path)
            dropped.append(os.path.basename(path))
    if dropped:
        _say(quiet, f"  dropped {len(dropped)} metrics chunk(s) past the checkpoint at task "
                    f"{done}: {dropped[0]}{' ...' if len(dropped) > 1 else ''}")
    present = {os.path.basename(p): p for _, _, p in list_chunks(run_dir)}
    missing = sorted(set(expected) - set(present))
    extra = sorted(set(present) - set(expected))
    if missing or extra:
        raise CheckpointError(
            f"{run_dir}: the metrics files do not match the checkpoint at task {done} "
            f"(missing: {missing[:3]}, unexpected: {extra[:3]}); the run directory was "
            "changed by hand")
    for name, digest in expected.items():
        if file_digest(present[name]) != digest:
            raise CheckpointError(f"{run_dir}: metrics file {name} changed since the "
                                  f"checkpoint at task {done} (SHA-256 mismatch)")
    return expected


# ----------------------------------------------------------------------------------------------
# Signals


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
            raise KeyboardInterrupt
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


# ----------------------------------------------------------------------------------------------
# Running


def _say(quiet: bool, msg: str) -> None:
    if not quiet:
        print(msg, file=sys.stderr, flush=True)


def describe(spec: RunSpec) -> str:
    c = spec.config
    kw = ", ".join(f"{k}={v:g}" if isinstance(v, (int, float)) else f"{k}={v}"
                   for k, v in c.env_kwargs)
    return (f"{c.env}({kw}) method={c.method} N={c.N}, {spec.seeds} seeds x {spec.tasks} "
            f"tasks, {c.cost_episodes}+{c.finetune_episodes} episodes/task, horizon "
            f"{c.horizon}")


def _make_trainer(spec: RunSpec):
    from pblrl_jax.loop import make_train

    try:
        return make_train(spec.config)
    except ValueError as e:
        raise ConfigError(f"method={spec.config.method!r} with env={spec.config.env!r} "
                          f"cannot be built: {e}") from None


def _check_identity(paths: RunPaths, meta: dict, identity: dict, ident_hash: str) -> None:
    diffs = yaml_config.diff_identity(meta.get("identity", {}), identity)
    if diffs or meta.get("identity_hash") != ident_hash:
        lines = "; ".join(f"{k}: {a!r} (checkpoint) -> {b!r} (config.yaml)" for k, a, b in diffs)
        raise ConfigError(
            f"{paths.config} differs from the config the checkpoint was made with: "
            f"{lines or 'identity hash differs'}. Resuming would not reproduce the run: "
            "revert the edit, or start a new run with `pblrl run`.")


def _shard(state):
    """Spreads the seed axis over the local devices where pblrl_jax.devices is available
    (a no-op on one device)."""
    try:
        from pblrl_jax import devices
    except ImportError:  # pragma: no cover
        return state
    return devices.shard_leading(state)


def _chunk_stats(m: dict, dt: float) -> dict:
    from pblrl_jax.experiment import task_returns

    ret = task_returns(m)
    steps = int(np.sum(m["steps"])) if "steps" in m else 0
    out = {"mean_return": float(ret.mean()), "env_steps": steps,
           "env_steps_per_s": steps / max(dt, 1e-9),
           "tasks_per_s": ret.shape[1] / max(dt, 1e-9)}
    if "cost" in m:
        out["mean_cost"] = float(np.mean(m["cost"]))
    return out


def _last_meta(m: dict, offset: int) -> Optional[dict]:
    if "is_meta" not in m or not np.any(m["is_meta"][0]):
        return None
    j = int(np.nonzero(m["is_meta"][0])[0][-1])
    out = {"task": offset + j + 1}
    for k in ("window_cost", "kl", "bound_sqrt", "bound_klinv"):
        # Methods without a bound (MAML) record NaN there: leave the key out, not a NaN.
        if k in m and not np.all(np.isnan(m[k][:, j])):
            out[k] = float(np.nanmean(m[k][:, j]))
    return out


@dataclasses.dataclass
class RunOutcome:
    run_dir: str
    status: str  # finished | already_finished
    tasks_done: int
    run_s: float
    compile_s: float


def execute(run_dir: str, spec: RunSpec, *, fresh: bool, quiet: bool = False,
            stop: Optional[StopFlag] = None, step: Optional[int] = None, label: str = "",
            plot: bool = True, cache_dir: Optional[str] = None) -> RunOutcome:
    """Runs (fresh=True) or resumes one run in `run_dir` up to `spec.tasks` tasks."""
    import jax
    import jax.numpy as jnp
    from tqdm.auto import tqdm

    from pblrl_jax.checkpoint import Checkpointer

    paths = RunPaths(run_dir)
    stop = stop or StopFlag(quiet)
    trainer = _make_trainer(spec)
    label = label or os.path.basename(os.path.normpath(run_dir))
    target = trainer.init(jnp.arange(spec.seeds))
    identity = spec.identity()
    ident_hash = yaml_config.identity_hash(identity)
    now = time.time()

    ckpt = None
    try:
        if fresh:
            os.makedirs(run_dir, exist_ok=True)
            yaml_config.dump_yaml(spec.to_dict(), paths.config, header=(
                f"Resolved by `pblrl run` on {time.strftime('%Y-%m-%d %H:%M:%S')}.\n"
                "`pblrl resume` refuses this file if a Config field or seeds differ from the\n"
                "checkpoint's; tasks, chunk, checkpoint_every and keep may be changed (e.g. to\n"
                "extend a finished run)."))
            progress = {"status": "starting", "tasks_done": 0, "tasks": spec.tasks,
                        "seeds": spec.seeds, "identity_hash": ident_hash, "started_at": now,
                        "sessions": 0, "run_s": 0.0, "compile_s": 0.0, "env_steps": 0}
            ckpt = Checkpointer(paths.checkpoints, keep=spec.keep)
            state, done, digests = target, 0, {}
            totals = {"run_s": 0.0, "compile_s": 0.0, "env_steps": 0}
        else:
            progress = read_progress(run_dir)
            if not os.path.isdir(paths.checkpoints) and not list_chunks(run_dir) and (
                    progress.get("tasks_done", 0) == 0):
                _say(quiet, f"{label}: no checkpoint yet (it stopped before its first task): "
                            "starting at task 0")
                return execute(run_dir, spec, fresh=True, quiet=quiet, stop=stop, label=label,
                               plot=plot, cache_dir=cache_dir)
            ckpt = Checkpointer(paths.checkpoints, keep=spec.keep, create=False)
            steps = ckpt.steps()
            if steps and (step is None or step in steps):  # config check before the restore
                meta = ckpt.read_meta(step if step is not None else steps[-1])
                _check_identity(paths, meta, identity, ident_hash)
            state, meta = ckpt.restore(target, step)
            _check_identity(paths, meta, identity, ident_hash)
            done = int(meta["tasks_done"])
            if spec.tasks < done:
                raise ConfigError(f"{paths.config}: tasks={spec.tasks} is below the {done} tasks "
                                  "already done")
            digests = _reconcile_metrics(run_dir, meta, quiet)
            totals = dict(meta.get("totals", {"run_s": 0.0, "compile_s": 0.0, "env_steps": 0}))
            progress["tasks"] = spec.tasks
            _say(quiet, f"{label}: resuming from the checkpoint at task {done}/{spec.tasks}")

        def ckpt_meta() -> dict:
            return {"identity": identity, "identity_hash": ident_hash, "config": spec.to_dict(),
                    "metrics_files": dict(digests), "totals": dict(totals),
                    "saved_at": time.time()}

        def write_progress(status: str, **extra) -> None:
            progress.update(status=status, tasks_done=done, updated_at=time.time(), pid=os.getpid(),
                            host=socket.gethostname(), **totals, **extra)
            _atomic_json(progress, paths.progress)

        progress["sessions"] = int(progress.get("sessions", 0)) + 1
        write_progress("running")
        if fresh:
            ckpt.save(0, state, ckpt_meta())
        last_ckpt = done

        if done >= spec.tasks:
            ckpt.close()
            write_progress("finished")
            _say(quiet, f"{label}: already finished ({done}/{spec.tasks} tasks)")
            return RunOutcome(run_dir, "already_finished", done, totals["run_s"],
                              totals["compile_s"])

        state = _shard(state)
        hyper = spec.config.hyper()
        plan, t = [], done
        while t < spec.tasks:
            k = min(spec.chunk, spec.tasks - t)
            plan.append(k)
            t += k
        compiled = {}
        for k in sorted(set(plan), reverse=True):
            t0 = time.perf_counter()
            compiled[k] = trainer.run_chunk.lower(state, hyper, k).compile()
            dt = time.perf_counter() - t0
            totals["compile_s"] += dt
            cache = jax.config.jax_compilation_cache_dir
            _say(quiet, f"{label}: compiled run_chunk for {k} tasks in {dt:.1f} s"
                        + (f" (persistent cache {cache})" if cache else " (no persistent cache)"))

        bar = tqdm(total=spec.tasks, initial=done, desc=label, unit="task", disable=quiet,
                   dynamic_ncols=True, file=sys.stderr, smoothing=0.3)
        try:
            for k in plan:
                if stop.signum is not None:
                    break
                t0 = time.perf_counter()
                state, m = compiled[k](state, hyper)
                m = jax.device_get(m)
                dt = time.perf_counter() - t0
                name, digest = _write_chunk(run_dir, done, done + k, m)
                digests[name] = digest
                stats = _chunk_stats(m, dt)
                totals["run_s"] += dt
                totals["env_steps"] += stats["env_steps"]
                meta_stats = _last_meta(m, done)
                done += k
                extra = {"last_chunk": dict(stats, start=done - k, end=done)}
                if meta_stats:
                    extra["last_meta"] = meta_stats
                if done - last_ckpt >= spec.checkpoint_every or done == spec.tasks:
                    ckpt.save(done, state, ckpt_meta())
                    last_ckpt = done
                write_progress("running", **extra)
                bar.set_postfix_str(f"ret={stats['mean_return']:.1f}, "
                                    f"steps/s={stats['env_steps_per_s']:.3g}", refresh=False)
                bar.update(k)
        finally:
            bar.close()

        if stop.signum is not None and done < spec.tasks:
            if last_ckpt != done:
                ckpt.save(done, state, ckpt_meta())
            ckpt.close()
            name = signal.Signals(stop.signum).name
            write_progress("interrupted", message=f"stopped by {name}")
            _write_summary(run_dir, spec, state, totals)
            raise Interrupted(
                f"{label}: stopped by {name} after {done}/{spec.tasks} tasks; checkpoint saved at "
                f"task {done}. Continue with: pblrl resume {run_dir}", stop.signum)

        ckpt.close()  # waits for the async saves
        write_progress("finished")
        _write_summary(run_dir, spec, state, totals)
        if plot:
            try:
                from pblrl_jax import plotting

                plotting.plot_dirs([run_dir], os.path.join(paths.plots, "returns.png"))
            except Exception as e:  # plots are a convenience: never fail a finished run on them
                _say(quiet, f"{label}: plotting failed: {e}")
        return RunOutcome(run_dir, "finished", done, totals["run_s"], totals["compile_s"])
    except BaseException:
        if ckpt is not None:  # release orbax threads, so no noise after the error message
            ckpt.close(quiet=True)
        raise


def _write_summary(run_dir: str, spec: RunSpec, state, totals: dict) -> Optional[dict]:
    from pblrl_jax import experiment

    metrics, covered = load_metrics(run_dir)
    if not covered:
        return None
    res = experiment.Results(
        config=spec.config, metrics=metrics, n_seeds=spec.seeds, n_tasks=covered,
        wall_s=totals["run_s"] + totals["compile_s"], compile_s=totals["compile_s"],
        state=state)
    s = experiment.summarize(res)
    s.update(tasks_planned=spec.tasks, identity_hash=spec.identity_hash())
    _atomic_json(s, os.path.join(run_dir, SUMMARY_FILE))
    return s


def _prepare_out(out: str, overwrite: bool) -> None:
    if os.path.exists(out) and not os.path.isdir(out):
        raise RunDirError(f"{out} exists and is not a directory")
    if os.path.isdir(out) and os.listdir(out):
        ours = is_run_dir(out) or is_group_dir(out)
        if not overwrite:
            what = ""
            if is_run_dir(out):
                p = read_progress(out)
                what = f" (a {p.get('status')} run, {p.get('tasks_done')}/{p.get('tasks')} tasks)"
            elif is_group_dir(out):
                what = f" (a group of {len(find_runs(out))} runs)"
            hint = f", or `pblrl resume {out}` to continue it" if ours else ""
            raise RunDirError(f"{out} already exists{what}; pass --overwrite to replace it{hint}")
        if not ours:
            raise RunDirError(f"{out} is not empty and is not a pblrl run directory; refusing to "
                              "delete it even with --overwrite")
        shutil.rmtree(out)


def default_out(config_path: str) -> str:
    return os.path.join("runs", os.path.splitext(os.path.basename(config_path))[0])


def start(config_path: str, out: Optional[str] = None, overrides=(), overwrite: bool = False,
          quiet: bool = False, plot: bool = True) -> list[RunOutcome]:
    """`pblrl run`: validates the whole experiment, then runs each of its runs in turn."""
    exp = yaml_config.load(config_path, overrides)
    for spec in exp.runs:  # fail before running anything when a method cannot be built
        _make_trainer(spec)
    out = out or default_out(config_path)
    _prepare_out(out, overwrite)
    os.makedirs(out, exist_ok=True)
    if exp.grouped:
        yaml_config.dump_yaml(exp.spec, os.path.join(out, EXPERIMENT_FILE), header=(
            f"Experiment from {config_path}" + (f" with --set {' '.join(overrides)}"
                                                if overrides else "")
            + f".\nRuns: {', '.join(s.name for s in exp.runs)}; `pblrl resume` continues them."))
    return _run_all(out, exp, quiet=quiet, plot=plot, resume=False)


def _run_all(out: str, exp, *, quiet: bool, plot: bool, resume: bool,
             step: Optional[int] = None) -> list[RunOutcome]:
    outcomes = []
    with StopFlag(quiet) as stop:
        for i, spec in enumerate(exp.runs):
            run_dir = os.path.join(out, spec.name) if exp.grouped else out
            label = spec.name or os.path.basename(os.path.normpath(out))
            if exp.grouped:
                label = f"[{i + 1}/{len(exp.runs)}] {label}"
            if resume and is_run_dir(run_dir):
                prog = read_progress(run_dir)
                if prog.get("status") == "finished" and prog.get("tasks_done") == spec.tasks:
                    _say(quiet, f"{label}: already finished ({spec.tasks} tasks)")
                    continue
                spec_dir = yaml_config.load_run_spec(os.path.join(run_dir, CONFIG_FILE))
                outcomes.append(execute(run_dir, spec_dir, fresh=False, quiet=quiet, stop=stop,
                                        step=step, label=label, plot=plot))
            else:
                if resume and os.path.isdir(run_dir) and os.listdir(run_dir):
                    raise RunDirError(f"{run_dir} exists but is not a pblrl run directory")
                _say(quiet, f"{label}: {describe(spec)}")
                outcomes.append(execute(run_dir, spec, fresh=True, quiet=quiet, stop=stop,
                                        label=label, plot=plot))
            if stop.signum is not None and i + 1 < len(exp.runs):
                raise Interrupted(
                    f"stopped by {signal.Signals(stop.signum).name} after run {i + 1}/"
                    f"{len(exp.runs)}; continue with: pblrl resume {out}", stop.signum)
    if exp.grouped and plot and outcomes:
        try:
            from pblrl_jax import plotting

            plotting.plot_dirs([out], os.path.join(out, PLOTS_DIR, "returns.png"))
        except Exception as e:
            _say(quiet, f"plotting failed: {e}")
    return outcomes


def resume(path: str, quiet: bool = False, step: Optional[int] = None,
           plot: bool = True) -> list[RunOutcome]:
    """`pblrl resume`: continues a run (or every unfinished run of a group) from its checkpoint."""
    if not os.path.isdir(path):
        raise RunDirError(f"{path}: no such run directory")
    if is_group_dir(path):
        spec = yaml_config.read_yaml(os.path.join(path, EXPERIMENT_FILE))
        exp = yaml_config.parse(spec, source=os.path.join(path, EXPERIMENT_FILE))
        if step is not None:
            raise RunDirError("--step applies to one run: give that run's directory")
        return _run_all(path, exp, quiet=quiet, plot=plot, resume=True)
    if not is_run_dir(path):
        raise RunDirError(f"{path} is not a pblrl run directory (no {CONFIG_FILE} and "
                          f"{PROGRESS_FILE}, no {EXPERIMENT_FILE})")
    spec = yaml_config.load_run_spec(os.path.join(path, CONFIG_FILE))
    exp = yaml_config.Experiment(source=path, spec={}, runs=(spec,), grouped=False)
    return _run_all(path, exp, quiet=quiet, plot=plot, resume=True, step=step)


# ----------------------------------------------------------------------------------------------
# Info


def checkpoint_steps(run_dir: str) -> list[int]:
    d = os.path.join(run_dir, CHECKPOINT_DIR)
    if not os.path.isdir(d):
        return []
    return sorted(int(n) for n in os.listdir(d)
                  if n.isdigit() and os.path.isdir(os.path.join(d, n)))


def _pid_alive(pid) -> bool:
    try:
        os.kill(int(pid), 0)
        return True
    except (OSError, TypeError, ValueError):
        return False


def info_dict(run_dir: str) -> dict:
    prog = read_progress(run_dir)
    status = prog.get("status", "?")
    if status in ("running", "starting") and (prog.get("host") == socket.gethostname()
                                               and not _pid_alive(prog.get("pid"))):
        status = "stopped (its process is gone: killed?)"
    try:
        cfg = yaml_config.read_yaml(os.path.join(run_dir, CONFIG_FILE))
    except ConfigError as e:
        cfg = {"error": str(e)}
    return {"run_dir": run_dir, "status": status, "progress": prog, "config": cfg,
            "checkpoints": checkpoint_steps(run_dir),
            "metrics_chunks": len(list_chunks(run_dir))}


def format_info(run_dir: str) -> str:
    d = info_dict(run_dir)
    p, c = d["progress"], d["config"]
    done, total = p.get("tasks_done", 0), p.get("tasks", 0)
    lines = [f"run:         {run_dir}",
             f"status:      {d['status']}, {done}/{total} tasks "
             f"({100.0 * done / max(total, 1):.0f}%), {p.get('seeds')} seeds"]
    run_s, comp_s = p.get("run_s", 0.0), p.get("compile_s", 0.0)
    if run_s:
        lines.append(f"time:        {run_s:.1f} s running + {comp_s:.1f} s compiling over "
                     f"{p.get('sessions', 1)} session(s); {done / run_s:.2f} tasks/s, "
                     f"{p.get('env_steps', 0) / run_s:.3g} env steps/s (all seeds)")
    if done < total and run_s and p.get("status") != "finished":
        lines.append(f"remaining:   ~{(total - done) * run_s / max(done, 1):.0f} s at that rate")
    ck = d["checkpoints"]
    lines.append(f"checkpoints: {ck if ck else 'none'}")
    lc = p.get("last_chunk")
    if lc:
        lines.append(f"last chunk:  tasks {lc['start']}-{lc['end']}: mean return "
                     f"{lc['mean_return']:.2f}" + (f", mean cost {lc['mean_cost']:.3f}"
                                                  if "mean_cost" in lc else "")
                     + f"  ({lc['tasks_per_s']:.2f} tasks/s, {lc['env_steps_per_s']:.3g} "
                       "steps/s)")
    lm = p.get("last_meta")
    if lm:
        fmt = {"window_cost": ".3f", "kl": ".4g", "bound_sqrt": ".3f", "bound_klinv": ".3f"}
        parts = [f"{k} {lm[k]:{f}}" for k, f in fmt.items() if k in lm]
        # MAML's meta updates carry no bound.
        lines.append(f"last meta:   task {lm['task']}: "
                     + (", ".join(parts) + " (mean over seeds)" if parts else "no bound (method "
                        "without a PAC-Bayes bound)"))
    if p.get("message"):
        lines.append(f"message:     {p['message']}")
    lines.append("config:")
    for k, v in c.items():
        lines.append(f"  {k}: {json.dumps(v) if isinstance(v, (dict, list)) else v}")
    return "\n".join(lines)
