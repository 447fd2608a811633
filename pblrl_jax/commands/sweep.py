"""`pblrl sweep`: every point of an experiment's sweep grid x the seeds in one jitted call.

The grid is the config's `sweep:` block (the same one `pblrl run` runs point by point) plus any
`--grid` axes (added to a mapping block's axes; crossed with a list block's points); every key
must be a traced field (`config.TRACED`). Each point is written as a finished run directory
DIR/<point>/ (the name `pblrl run` gives it), so `pblrl plot` and `pblrl info` treat it like
any run. A sweep is one call and is not checkpointed: each point's
directory is written whole at the end.

Several processes (`pblrl sweep ... --distributed`): every process runs the same call, the grid
points (or, where they do not divide over the devices, the seeds) sharded over all processes'
devices (`driver.run_chunks`); each chunk's metrics are gathered onto every process and process
0 alone writes DIR.
"""

from __future__ import annotations

from pblrl_jax.commands import flags

import os
from typing import Optional

from pblrl_jax.runs import console, devices, metrics_store, rundir, experiment_file as yaml_config
from pblrl_jax.runs.distributed import primary_does, say
from pblrl_jax.runs.groups import warn_no_meta_update
from pblrl_jax.runs.start import make_trainer
from pblrl_jax.core.config import TRACED, untraced
from pblrl_jax.runs.errors import ConfigError


def sweep_to_dir(config_path: str, grid: dict, out: Optional[str] = None, overrides=(),
                 settings: Optional[dict] = None, overwrite: bool = False, quiet: bool = False,
                 plot: bool = True) -> dict:
    """Runs the grid of `config_path` (its sweep block and the typed `grid` axes) in one call."""
    from pblrl_jax.runs.sweep import run_configs

    raw = yaml_config.apply_settings(
        yaml_config.apply_overrides(yaml_config.read_yaml(config_path), overrides), settings)
    sweep = yaml_config.add_grid(config_path, raw.get("sweep"), grid)
    if not sweep:
        raise ConfigError("pblrl sweep needs at least one --grid key=v1,v2,... (or a sweep: "
                          "block in the config)")
    keys = list(sweep[0] if isinstance(sweep, list) else sweep)
    not_traced = untraced(keys)
    if not_traced:
        raise ConfigError(f"{config_path}: sweep over {not_traced} cannot run in one call "
                          f"(allowed: {TRACED}); `pblrl run` runs such a sweep point by point")
    if isinstance(raw.get("method"), list):
        raise ConfigError(f"{config_path}: pblrl sweep takes a config with one method (it has "
                          f"{raw['method']})")
    raw["sweep"] = sweep
    raw["seed_groups"] = 1  # one vmapped call: what its points' config.yaml must say
    exp = yaml_config.parse(raw, source=config_path,
                            given=yaml_config.given_on_command_line(overrides, settings))
    for note in exp.notes:
        say(quiet, f"pblrl: note: {note}")
    specs = exp.runs
    out = out or rundir.default_out(config_path) + "-sweep"
    trainer = make_trainer(specs[0])
    # Process 0 alone owns DIR; the others wait for it and fail with one line if it failed.
    primary_does(lambda: rundir.prepare_out(out, overwrite), f"to prepare {out}")
    seeds, tasks = specs[0].seeds, specs[0].tasks
    say(quiet, f"{out}: {len(specs)} grid points x {seeds} seeds x {tasks} tasks in one call")
    warn_no_meta_update(specs, quiet)

    def progress(state, done, m, dt):
        say(quiet, f"{out}: {done}/{tasks} tasks ({dt:.1f} s for the last "
                   f"{m['steps'].shape[2]})")

    try:
        res = run_configs([s.config for s in specs], seeds, tasks, specs[0].chunk, trainer,
                          on_chunk=progress, seed_ids=specs[0].seed_ids)
    except KeyboardInterrupt:  # not checkpointed: say so, rather than a checkpoint's message
        import signal

        from pblrl_jax.runs.errors import Interrupted

        raise Interrupted(f"{out}: sweep stopped by SIGINT before it completed; a sweep is "
                          "one call, not checkpointed, so nothing was written: run it again "
                          "(or `pblrl run` it point by point, checkpointed)",
                          signal.SIGINT) from None
    wall = res.run_s + res.compile_s
    info = {"out": out, "points": [s.name for s in specs],
            "dirs": [os.path.join(out, s.name) for s in specs], "wall_s": wall,
            "compile_s": res.compile_s}
    if devices.is_primary():  # the metrics are whole on every process; process 0 writes them
        _write(out, config_path, raw, specs, keys, res, info, plot)
    if not quiet and devices.is_primary():
        console.result(f"{out}: {len(specs)} grid points x {seeds} seeds x {tasks} tasks in one "
                       f"call: {wall:.1f} s ({res.compile_s:.1f} s compiling)")
    return info


def _write(out: str, config_path: str, raw: dict, specs, keys: list, res, info: dict,
           plot: bool) -> None:
    """DIR/experiment.yaml, a finished run directory per grid point (its metrics
    `res.metrics[k][i]`, [S, T, ...]), the plots and DIR/sweep.json (`info`)."""
    wall = info["wall_s"]
    rundir.write_experiment(out, raw, header=(
        f"Sweep from {config_path}: {len(specs)} points in one vmapped call (no checkpoints)."))
    for i, spec in enumerate(specs):
        d = info["dirs"][i]
        metrics = {k: v[i] for k, v in res.metrics.items()}
        point = {k: getattr(spec.config, k) for k in keys}
        metrics_store.write_finished_run(
            d, spec, metrics, wall_s=wall / len(specs), compile_s=res.compile_s / len(specs),
            header=f"Grid point {spec.name} of `pblrl sweep {config_path}` (one vmapped call; "
                   "no checkpoints).",
            extra_summary={"sweep_point": point, "sweep_wall_s": wall,
                           "sweep_compile_s": res.compile_s, "sweep_points": len(specs)},
            extra_progress={"sweep": True})
    if plot:
        from pblrl_jax.viz import plotting

        plotting.plot_dirs([out])
    rundir.write_json(os.path.join(out, rundir.SWEEP_FILE), info)


SWEEP_EPILOG = """\
examples:
  pblrl sweep experiments/fig6a.yaml                # its sweep: block (N = 25, 50, 100)
  pblrl sweep experiments/default.yaml --grid beta=0.01,0.03 --grid lam=0.2,0.5 --seeds 4
  pblrl sweep experiments/default.yaml \\
      --set 'sweep=[{{alpha: 0.001, beta: 0.1}}, {{alpha: 0.01, beta: 0.03}}]'   # 2 points

Sweepable (traced) keys: {traced}. A config's sweep: block is the same grid that
`pblrl run` runs point by point; here every grid point x seed runs in one jitted, vmapped call,
and each point is written to DIR/<key=value,...>/ as a finished run. A block may be a list of
points (run as given, not crossed); --grid axes are crossed with each of them.
"""


def register(sub, fmt) -> None:
    """`pblrl sweep`'s flags."""
    from pblrl_jax.core.config import TRACED

    w = sub.add_parser("sweep", help="a hyper-parameter grid x seeds in one jitted call",
                       description="Run every point of a grid of traced hyper-parameters times "
                                   "the seeds in one vmapped call.",
                       epilog=SWEEP_EPILOG.format(traced=", ".join(TRACED)),
                       formatter_class=fmt)
    w.add_argument("config", metavar="CONFIG", help="experiment YAML with one method")
    w.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...",
                   help="a grid axis; repeatable (the grid is their product, crossed with the "
                        "config's sweep: points)")
    w.add_argument("--seeds", type=int, metavar="S")
    w.add_argument("--tasks", type=int, metavar="T")
    w.add_argument("--out", metavar="DIR", help="output directory (default runs/<config>-sweep)")
    flags.overrides_flag(w, "override a config key, as in `pblrl run`")
    w.add_argument("--overwrite", action="store_true", help="replace an existing DIR")
    flags.common(w)
    flags.distributed_flags(w)
    w.set_defaults(main=main)


def main(a) -> int:
    flags.start_jax(a)
    from pblrl_jax.runs.errors import ConfigError
    from pblrl_jax.runs.sweep import parse_grid

    try:
        grid = parse_grid(a.grid)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    sweep_to_dir(a.config, grid, out=a.out, overrides=a.overrides, settings=flags.settings(a),
                       overwrite=a.overwrite, quiet=a.quiet, plot=not a.no_plot)
    return 0
