"""Run-directory front ends of `pblrl certify` and `pblrl sweep`.

- `certify_dir(run_dir, n_tasks, delta, step)`: restores a run's checkpoint (finished or not),
  computes `certify.certify` for every seed and writes DIR/certificate.json (the latest call)
  and DIR/certificates/<tasks done>.json (one per certified checkpoint, kept).
- `certify_all(run_dir, ...)`: the same for every kept checkpoint past the first meta update, so
  that `pblrl plot` draws the held-out cost at several meta updates.
- `read_certificates(run_dir)`: those certificates, oldest first.
- `sweep_to_dir(config_path, grid, out, ...)`: runs the grid times the seeds in one jitted call
  (`sweep.run_sweep`) and writes each grid point as a finished run directory
  DIR/<key=value,...>/ (config.yaml, metrics/, summary.json, progress.json), so `pblrl plot`,
  `pblrl info` and `pblrl certify`-free analysis treat it like any run. A sweep is one call and
  is not checkpointed: an interrupted sweep leaves nothing half-written (each point's directory
  is written whole at the end).
"""

from __future__ import annotations

import glob
import json
import os
import time
from typing import Optional

import jax
import jax.numpy as jnp

from pblrl_jax import runner, yaml_config
from pblrl_jax.errors import CheckpointError, ConfigError, RunDirError

CERTIFICATE_FILE = "certificate.json"
CERTIFICATES_DIR = "certificates"


def load_state(run_dir: str, step: Optional[int] = None):
    """(RunSpec, Trainer, LoopState, tasks_done) of the checkpoint of `run_dir` (default latest)."""
    from pblrl_jax.checkpoint import Checkpointer

    if not runner.is_run_dir(run_dir):
        raise RunDirError(f"{run_dir} is not a pblrl run directory (no config.yaml/progress.json)")
    paths = runner.RunPaths(run_dir)
    spec = yaml_config.load_run_spec(paths.config)
    if not os.path.isdir(paths.checkpoints):
        raise CheckpointError(f"{run_dir} has no checkpoints/ (a sweep point, or a run stopped "
                              "before its first checkpoint): nothing to restore")
    trainer = runner._make_trainer(spec)
    target = trainer.init(jnp.arange(spec.seeds))
    ckpt = Checkpointer(paths.checkpoints, keep=spec.keep, create=False)
    try:
        state, meta = ckpt.restore(target, step)
    finally:
        ckpt.close(quiet=True)
    runner._check_identity(paths, meta, spec.identity(), spec.identity_hash())
    return spec, trainer, state, int(meta["tasks_done"])


def certify_dir(run_dir: str, n_tasks: int = 1000, delta: Optional[float] = None,
                step: Optional[int] = None, quiet: bool = False) -> dict:
    from pblrl_jax.certify import certify

    spec, trainer, state, done = load_state(run_dir, step)
    if spec.config.method != "pblrl":
        raise ConfigError(f"{run_dir}: certify needs a PB-LRL run; its method is "
                          f"{spec.config.method!r}")
    t0 = time.perf_counter()
    try:
        seeds = certify(trainer, state, n_tasks=n_tasks, delta=delta)
    except ValueError as e:
        raise ConfigError(f"{run_dir}: {e}") from None
    n_meta = spec.config.N
    out = {
        "run_dir": os.path.abspath(run_dir), "tasks_done": done,
        # The meta update that closed the certified window (tasks are counted from 1).
        "last_meta_task": (done // n_meta) * n_meta, "heldout_tasks": n_tasks,
        "delta": spec.config.delta if delta is None else delta, "seconds": time.perf_counter() - t0,
        "all_heldout_below_bound_klinv": all(s["heldout_below_bound_klinv"] for s in seeds),
        "terms": {
            "bound_sqrt": "eq. 5 on the last window's recorded mean cost (P that generated it, "
                          "prior fixed before it); probability 1 - delta",
            "bound_klinv": "kl-inverse form of the same; probability 1 - delta",
            "bound_klinv_mc": "kl-inverse form with the window's Monte-Carlo mean cost replaced "
                              "by its sample-convergence upper end kl^-1(c, ln(2/delta)/N) "
                              "(Langford and Caruana); probability 1 - 2 delta",
            "heldout_test_bound": "kl^-1(held-out mean cost, ln(1/delta)/M)",
        },
        "seeds": seeds,
    }
    runner._atomic_json(out, os.path.join(run_dir, CERTIFICATE_FILE))
    os.makedirs(os.path.join(run_dir, CERTIFICATES_DIR), exist_ok=True)
    runner._atomic_json(out, os.path.join(run_dir, CERTIFICATES_DIR, f"{done:08d}.json"))
    return out


def certify_all(run_dir: str, n_tasks: int = 1000, delta: Optional[float] = None,
                quiet: bool = False) -> list[dict]:
    """`certify_dir` for every kept checkpoint that follows a meta update, oldest first.

    The held-out tasks are the same at every checkpoint (their keys depend on the seed only), so
    the certificates compare one P after another on one test set.
    """
    if not runner.is_run_dir(run_dir):
        raise RunDirError(f"{run_dir} is not a pblrl run directory (no config.yaml/progress.json)")
    spec = yaml_config.load_run_spec(runner.RunPaths(run_dir).config)
    steps = [s for s in runner.checkpoint_steps(run_dir) if s >= spec.config.N]
    if not steps:
        raise CheckpointError(f"{run_dir}: no checkpoint at or after the first meta update (task "
                              f"{spec.config.N}); checkpoints: {runner.checkpoint_steps(run_dir)}")
    return [certify_dir(run_dir, n_tasks, delta, step=s, quiet=quiet) for s in steps]


def read_certificates(run_dir: str) -> list[dict]:
    """The certificates of `run_dir`, oldest first: DIR/certificates/*.json, else DIR/certificate.json."""
    paths = sorted(glob.glob(os.path.join(run_dir, CERTIFICATES_DIR, "*.json")))
    if not paths:
        paths = [os.path.join(run_dir, CERTIFICATE_FILE)]
    out = []
    for path in paths:
        try:
            with open(path) as f:
                out.append(json.load(f))
        except (OSError, ValueError):
            continue
    return sorted(out, key=lambda c: c.get("tasks_done", 0))


def format_certificate(cert: dict) -> str:
    rows = [f"{cert['run_dir']}: {cert['heldout_tasks']} held-out tasks per seed, delta "
            f"{cert['delta']:g}, after {cert['tasks_done']} tasks",
            "seed  window_cost  bound_sqrt  bound_klinv  bound_klinv_mc  heldout_cost  "
            "heldout_test_bound  below"]
    for s in cert["seeds"]:
        rows.append(f"{s['seed']:>4}  {s['window_cost']:11.4f}  {s['bound_sqrt']:10.4f}  "
                    f"{s['bound_klinv']:11.4f}  {s['bound_klinv_mc']:14.4f}  "
                    f"{s['heldout_cost']:12.4f}  {s['heldout_test_bound']:18.4f}  "
                    f"{'yes' if s['heldout_below_bound_klinv'] else 'NO'}")
    return "\n".join(rows)


def _point_name(point: dict) -> str:
    return ",".join(f"{k}={v:g}" for k, v in point.items())


def sweep_to_dir(config_path: str, grid_specs: list, out: Optional[str] = None, overrides=(),
                 overwrite: bool = False, quiet: bool = False, plot: bool = True) -> dict:
    from pblrl_jax import experiment
    from pblrl_jax.sweep import parse_grid, run_sweep

    try:
        grid = parse_grid(grid_specs)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    raw = yaml_config.apply_overrides(yaml_config.read_yaml(config_path), overrides)
    # A config's own `sweep:` block (e.g. experiments/fig6a.yaml) becomes the grid, so the
    # figure's N sweep is one call; --grid axes are added to it.
    for key, values in (raw.pop("sweep", None) or {}).items():
        if key in grid:
            raise ConfigError(f"--grid {key!r} is also in {config_path}'s sweep block")
        try:
            grid.update(parse_grid([f"{key}={','.join(map(str, values))}"]))
        except (ValueError, TypeError) as e:
            raise ConfigError(f"{config_path}: sweep block: {e}") from None
    if not grid:
        raise ConfigError("pblrl sweep needs at least one --grid key=v1,v2,... (or a sweep: "
                          "block in the config)")
    exp = yaml_config.parse(raw, source=config_path)
    if len(exp.runs) != 1:
        raise ConfigError(f"{config_path}: pblrl sweep takes a config with one method and no "
                          f"sweep: block (it has {len(exp.runs)} runs)")
    spec = exp.runs[0]
    out = out or runner.default_out(config_path) + "-sweep"
    runner._prepare_out(out, overwrite)
    trainer = runner._make_trainer(spec)
    try:
        res = run_sweep(spec.config, grid, n_seeds=spec.seeds, n_tasks=spec.tasks,
                        chunk_size=spec.chunk, trainer=trainer)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    os.makedirs(out, exist_ok=True)
    dirs = []
    per_point_wall = res.wall_s / len(res.points)
    for i, point in enumerate(res.points):
        d = os.path.join(out, _point_name(point))
        os.makedirs(d, exist_ok=True)
        pspec = yaml_config.RunSpec(config=spec.config.replace(**point), seeds=spec.seeds,
                                    tasks=spec.tasks, chunk=spec.chunk,
                                    checkpoint_every=spec.checkpoint_every, keep=spec.keep,
                                    name=_point_name(point), description=spec.description)
        yaml_config.dump_yaml(pspec.to_dict(), os.path.join(d, runner.CONFIG_FILE), header=(
            f"Grid point {_point_name(point)} of `pblrl sweep {config_path}` (one vmapped call; "
            "no checkpoints)."))
        metrics = {k: v[i] for k, v in res.metrics.items()}
        runner._write_chunk(d, 0, spec.tasks, metrics)
        r = experiment.Results(config=pspec.config, metrics=metrics, n_seeds=spec.seeds,
                               n_tasks=spec.tasks, wall_s=per_point_wall,
                               compile_s=res.compile_s / len(res.points), state=None)
        summary = experiment.summarize(r)
        summary.update(sweep_point=point, sweep_wall_s=res.wall_s,
                       sweep_compile_s=res.compile_s, sweep_points=len(res.points))
        runner._atomic_json(summary, os.path.join(d, runner.SUMMARY_FILE))
        runner._atomic_json({"status": "finished", "tasks_done": spec.tasks, "tasks": spec.tasks,
                             "seeds": spec.seeds, "sweep": True, "updated_at": time.time()},
                            os.path.join(d, runner.PROGRESS_FILE))
        dirs.append(d)
    if plot:
        from pblrl_jax import plotting

        plotting.plot_dirs([out], os.path.join(out, runner.PLOTS_DIR, "returns.png"))
    info = {"out": out, "points": res.points, "dirs": dirs, "wall_s": res.wall_s,
            "compile_s": res.compile_s}
    runner._atomic_json(info, os.path.join(out, "sweep.json"))
    if not quiet:
        print(f"{out}: {len(res.points)} grid points x {spec.seeds} seeds x {spec.tasks} tasks in "
              f"one call: {res.wall_s:.1f} s ({res.compile_s:.1f} s compiling)")
    return info
