"""The `pblrl` command: argument parsing only; the subcommands live in `pblrl_jax.commands`.

Errors in configs, run directories and checkpoints print one line and exit with status 2;
a run stopped by SIGINT/SIGTERM checkpoints and exits with 128 + the signal number.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Optional, Sequence

RUN_EPILOG = """\
examples:
  pblrl run experiments/default.yaml                 # -> runs/default
  pblrl run experiments/fig2a.yaml --seeds 2 --tasks 100 --out runs/fig2a-small
  pblrl run experiments/default.yaml --set N=25 --set env_kwargs.s=0.5 --out runs/s05
  pblrl run experiments/default.yaml --set method=[pblrl,single_task]   # DIR/<method>
  pblrl run experiments/fig6a.yaml --quiet           # sweep: runs/fig6a/N=25, N=50, N=100
  pblrl run experiments/fig2a.yaml --seed-ids 0:5 --seed-groups 1 --out runs/job0 \
      --resume-if-exists                             # one job of an array; `pblrl merge` joins

The persistent compilation cache is ~/.cache/pblrl-jax/jax, or $PBLRL_JAX_CACHE, or
--cache-dir (the value "off" disables it). Ctrl-C (or SIGTERM) stops after the current
chunk, checkpoints and exits with 130 (143); `pblrl resume DIR` continues bit-identically.
"""

RESUME_EPILOG = """\
examples:
  pblrl resume runs/default             # continue from the latest checkpoint
  pblrl resume runs/fig2a               # a group: every unfinished run, in order
  pblrl resume runs/default --step 100  # from an older checkpoint (metrics past it dropped)
  pblrl resume runs/default --repair    # recompute damaged or missing metrics chunks

DIR/config.yaml is checked against the checkpoint: any changed Config field or seeds is
refused (exit 2). tasks, chunk, checkpoint_every and keep may be edited, e.g. raise tasks
to extend a finished run.
"""

PLOT_EPILOG = """\
examples:
  pblrl plot runs/default                            # runs/default/plots/returns.png (+ _bounds)
  pblrl plot runs/default --out default.png          # also writes default_bounds.png
  pblrl plot runs/fig2a --out fig2a.png --band 0.1std
  pblrl plot runs/a runs/b --out ab.png --ema 0.9 --title "s=0.1 vs s=0.5"
"""

INFO_EPILOG = """\
examples:
  pblrl info runs/default
  pblrl info runs/fig6a          # every run of a group
  pblrl info runs/default --json
"""


def _seed_groups(text: str):
    """--seed-groups: "auto" or an integer >= 1 (checked against the seeds by the config)."""
    from pblrl_jax.runs.experiment_file import seed_groups_value

    v = seed_groups_value(text)
    if v is None:
        raise argparse.ArgumentTypeError(f"{text!r} is invalid: allowed an integer >= 1 or auto")
    return v


def _parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    p = argparse.ArgumentParser(
        prog="pblrl", formatter_class=fmt,
        description="PAC-Bayes lifelong RL (PB-LRL) in JAX: run, resume, plot and inspect "
                    "experiments.",
        epilog="run `pblrl COMMAND --help` for a command's options and examples")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _run_parser(sub, fmt)
    _resume_parser(sub, fmt)
    _plot_parser(sub, fmt)
    _certify_parser(sub, fmt)
    _render_parser(sub, fmt)
    _sweep_parser(sub, fmt)
    _export_parser(sub, fmt)
    _merge_parser(sub, fmt)
    _info_parser(sub, fmt)
    _compare_parser(sub, fmt)
    _bench_parser(sub, fmt)
    return p


def _run_parser(sub, fmt) -> None:
    """`pblrl run`'s flags."""
    r = sub.add_parser("run", help="run an experiment from a YAML config",
                       description="Run an experiment YAML into a run directory (config.yaml, "
                                   "metrics/, checkpoints/, summary.json, plots/).",
                       epilog=RUN_EPILOG, formatter_class=fmt)
    r.add_argument("config", metavar="CONFIG", help="experiment YAML, e.g. experiments/fig2a.yaml")
    r.add_argument("--seeds", type=int, metavar="S", help="seeds (overrides the YAML's seeds)")
    r.add_argument("--tasks", type=int, metavar="T", help="tasks per seed (overrides tasks)")
    r.add_argument("--out", metavar="DIR", help="run directory (default runs/<config name>)")
    r.add_argument("--set", dest="overrides", action="extend", nargs="+", default=[],
                   metavar="KEY=VALUE",
                   help="override a config key (YAML value; dotted keys reach into "
                        "mappings: env_kwargs.s=0.5, episodes.cost=4); repeatable")
    r.add_argument("--chunk", type=int, metavar="K", help="tasks per jitted call")
    r.add_argument("--checkpoint-every", type=int, metavar="K",
                   help="tasks between checkpoints, a multiple of the chunk (default: the chunk)")
    r.add_argument("--keep", type=int, metavar="K", help="checkpoints kept (default 3)")
    r.add_argument("--seed-groups", type=_seed_groups, metavar="G",
                   help="run the seeds in G equal groups from threads, at most one per core "
                        "(default auto: groups of ~5 seeds, at least one per core; 1 is one "
                        "call; G > 1 equals it up to float rounding)")
    r.add_argument("--seed-ids", metavar="A:B",
                   help="run seeds A..B-1 only, each with the stream it has in a run of >= B "
                        "seeds (one job of an array; overrides seeds; `pblrl merge` joins the "
                        "jobs' run directories)")
    r.add_argument("--overwrite", action="store_true",
                   help="replace an existing run directory (otherwise refused)")
    _logger_flag(r)
    r.add_argument("--resume-if-exists", action="store_true",
                   help="if DIR holds this experiment's run, continue it as `pblrl resume DIR` "
                        "(another config there is refused); else start it: for requeued jobs")
    _common(r)
    _distributed_flags(r)


def _resume_parser(sub, fmt) -> None:
    """`pblrl resume`'s flags."""
    s = sub.add_parser("resume", help="continue a stopped run from its last checkpoint",
                       description="Continue a run (or every unfinished run of a group) from "
                                   "its latest checkpoint.",
                       epilog=RESUME_EPILOG, formatter_class=fmt)
    s.add_argument("dir", metavar="DIR", help="run or group directory")
    s.add_argument("--step", type=int, metavar="TASKS",
                   help="resume from the checkpoint taken after TASKS tasks (default: latest)")
    _logger_flag(s, resume=True)
    s.add_argument("--repair", action="store_true",
                   help="recompute damaged, missing or doubled metrics chunks from the last "
                        "checkpoint before the damage (bit-identical), then continue")
    _common(s)
    _distributed_flags(s)


def _plot_parser(sub, fmt) -> None:
    """`pblrl plot`'s flags."""
    pl = sub.add_parser("plot", help="plot learning curves and bounds of runs",
                        description="Plot EMA-smoothed task return against task index for each "
                                    "run at or below DIR, with a band across seeds, and the "
                                    "bounds at each meta update into FILE_bounds.png.",
                        epilog=PLOT_EPILOG, formatter_class=fmt)
    pl.add_argument("dirs", metavar="DIR", nargs="+", help="run or group directories")
    pl.add_argument("--out", metavar="FILE.png",
                    help="output PNG (default, for one DIR: DIR/plots/returns.png)")
    pl.add_argument("--ema", type=float, default=None, metavar="W",
                    help="EMA weight, 0 <= W < 1 (default: the paper's 0.99, lowered for runs "
                         "under 1000 tasks to 1 - 10/T so the curve does not lag; 0 = raw)")
    pl.add_argument("--band", choices=("ci95", "std", "0.1std", "none"), default="ci95",
                    help="band across seeds: the 95%% bootstrap interval of the mean over seeds "
                         "(default), +-std, the paper's +-0.1 std, or none")
    pl.add_argument("--title", help="figure title (default: env and task arguments)")


def _certify_parser(sub, fmt) -> None:
    """`pblrl certify`'s flags."""
    c = sub.add_parser("certify", help="certify the distribution a PB-LRL run learned",
                       description="Restore a run's checkpoint and, per seed, certify the "
                                   "distribution learned at the last meta update (PAC-Bayes + "
                                   "sample convergence on the re-created window, in cost and "
                                   "in return units), check it on fresh held-out tasks, and "
                                   "report the test-set and training-time bounds of the "
                                   "distribution that generated the window "
                                   "(docs/GUARANTEES.md).",
                       epilog=CERTIFY_EPILOG, formatter_class=fmt)
    c.add_argument("dir", metavar="DIR", help="a PB-LRL run directory")
    c.add_argument("--tasks", type=int, default=1000, metavar="M",
                   help="held-out tasks per seed (default %(default)s)")
    c.add_argument("--delta", type=float, metavar="D", help="confidence (default: the run's)")
    which = c.add_mutually_exclusive_group()
    which.add_argument("--step", type=int, metavar="TASKS",
                       help="checkpoint to use (default latest)")
    which.add_argument("--all", action="store_true",
                       help="certify every kept checkpoint past the first meta update (the "
                            "bounds figure then shows the held-out cost at each)")
    c.add_argument("--samples", type=int, default=10, metavar="L",
                   help="fresh thetas of the learned distribution per window task "
                        "(default %(default)s)")
    c.add_argument("--union", action="store_true",
                   help="with --all: every window at delta / K (K = windows certified), so the "
                        "K statements hold together with probability 1 - 2 delta")
    c.add_argument("--span", default="auto", metavar="auto|n1,n2,...|off",
                   help="span certificates: the last n tasks against the prior in force before "
                        "them, for each n declared here (default auto: N, 2N, 5N, 10N, 20N that "
                        "fit the run), the union paid over them; off: one window only")
    c.add_argument("--span-samples", type=int, default=None, metavar="L",
                   help="fresh thetas of the learned distribution per span task (default 50)")
    c.add_argument("--span-episodes", type=int, default=None, metavar="E",
                   help="zero-shot episodes of each of those thetas (default 1: for a budget "
                        "of L x E episodes, one per theta gives the most independent samples)")
    c.add_argument("--seed-groups", type=_seed_groups, default="auto", metavar="G",
                   help="evaluate the seeds in G equal groups from threads, at most one per "
                        "core (default auto: one per core on a CPU; one jitted call keeps "
                        "XLA's CPU runtime near one core)")
    c.add_argument("--joint", action="store_true",
                   help="all seeds together (each at delta / S, S = seeds): the S statements "
                        "(x K windows with --all --union) hold together at the stated confidence")
    c.add_argument("--json", action="store_true",
                   help="print JSON instead of tables: a list with one object per seed (and per "
                        "checkpoint with --all)")
    c.add_argument("--cache-dir", metavar="DIR", help="persistent JAX compilation cache")


def _render_parser(sub, fmt) -> None:
    """`pblrl render`'s flags."""
    rd = sub.add_parser("render", help="a video of one episode of a run's learned policy",
                        description="Restore a run's checkpoint, take one seed's learned policy "
                                    "(the mean of its distribution, or a theta drawn from it), "
                                    "roll one episode on a task of the run's stream or a fresh "
                                    "one, and write it as a GIF (or MP4 where an ffmpeg writer "
                                    "is installed). CartPole and LunarLander are drawn in 2-D, "
                                    "Swimmer with MuJoCo's renderer (a 2-D projection without "
                                    "OpenGL), other families as a plot of the observation.",
                        epilog=RENDER_EPILOG, formatter_class=fmt)
    rd.add_argument("dir", metavar="DIR", help="a run directory with checkpoints")
    rd.add_argument("--out", required=True, metavar="FILE.gif|FILE.mp4", help="the video file")
    rd.add_argument("--seed", type=int, default=0, metavar="S", help="seed (default %(default)s)")
    rd.add_argument("--task", default="new", metavar="T|new",
                    help="task T of the seed's task stream (T < tasks done: one it trained on), "
                         "or new: a fresh task from the family (default)")
    rd.add_argument("--theta", choices=("mean", "sample"), default="mean",
                    help="the distribution's mean (default) or a theta drawn from it")
    rd.add_argument("--horizon", type=int, metavar="H",
                    help="episode steps at most (default the run's horizon)")
    rd.add_argument("--frames", type=int, metavar="F",
                    help="frames at most, evenly spaced over the episode (default every step)")
    rd.add_argument("--fps", type=float, metavar="R",
                    help="frames per second (default the env's real time, at most 50)")
    rd.add_argument("--step", type=int, metavar="TASKS", help="checkpoint (default latest)")
    rd.add_argument("--key", type=int, default=0, metavar="K",
                    help="varies the fresh task, the sampled theta and the episode's noise")
    rd.add_argument("--json", action="store_true", help="print what was written as JSON")
    rd.add_argument("--cache-dir", metavar="DIR", help="persistent JAX compilation cache")


def _sweep_parser(sub, fmt) -> None:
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
    w.add_argument("--set", dest="overrides", action="extend", nargs="+", default=[],
                   metavar="KEY=VALUE", help="override a config key, as in `pblrl run`")
    w.add_argument("--overwrite", action="store_true", help="replace an existing DIR")
    _common(w)
    _distributed_flags(w)


def _export_parser(sub, fmt) -> None:
    """`pblrl export`'s flags."""
    e = sub.add_parser("export", help="write runs' metrics as one table (CSV or parquet)",
                       description="Write the metrics of every run at or below DIR as one tidy "
                                   "table: a row per (run, seed, task), a column per metric "
                                   "(episode returns as name[0], name[1], ...). Needs pandas.",
                       epilog=EXPORT_EPILOG, formatter_class=fmt)
    e.add_argument("dir", metavar="DIR", help="run or group directory")
    dest = e.add_mutually_exclusive_group()
    dest.add_argument("--csv", metavar="FILE", help="CSV file ('-' or nothing: stdout)")
    dest.add_argument("--parquet", metavar="FILE", help="parquet file (needs pyarrow)")


def _merge_parser(sub, fmt) -> None:
    """`pblrl merge`'s flags."""
    mg = sub.add_parser("merge", help="join runs of one config holding disjoint seed ranges",
                        description="Join run directories of one config that hold disjoint "
                                    "seed ranges (`pblrl run --seed-ids A:B`, e.g. the jobs of "
                                    "an array) into one run directory: metrics, checkpoints, "
                                    "progress and summary, read by info, plot, export, certify "
                                    "and continued by resume as one run.",
                        epilog=MERGE_EPILOG, formatter_class=fmt)
    mg.add_argument("out", metavar="OUT", help="the merged run directory (new)")
    mg.add_argument("dirs", metavar="DIR", nargs="+", help="run directories to merge")
    mg.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    mg.add_argument("--quiet", action="store_true", help="no messages")
    mg.add_argument("--no-plot", action="store_true", help="do not write OUT/plots/")


def _info_parser(sub, fmt) -> None:
    """`pblrl info`'s flags."""
    i = sub.add_parser("info", help="show a run's config, progress and latest metrics",
                       description="Show config, progress, checkpoints and latest metrics of "
                                   "each run at or below DIR.",
                       epilog=INFO_EPILOG, formatter_class=fmt)
    i.add_argument("dir", metavar="DIR", help="run or group directory")
    i.add_argument("--json", action="store_true", help="print JSON instead of text")


def _compare_parser(sub, fmt) -> None:
    """`pblrl compare`'s flags."""
    cmp_ = sub.add_parser("compare", help="two runs side by side: intervals over seeds and "
                                          "the probability of improvement",
                          description="Per run, the per-seed mean task return over all tasks "
                                      "and over the last --last tasks (the tasks both runs have "
                                      "done), as mean and interquartile mean (IQM) with 95% "
                                      "percentile-bootstrap intervals over seeds, and the "
                                      "probability that a seed of A beats a seed of B with its "
                                      "interval (rliable's conventions, pblrl_jax/core/intervals.py).",
                          formatter_class=fmt)
    cmp_.add_argument("dir_a", metavar="DIR_A", help="run directory A")
    cmp_.add_argument("dir_b", metavar="DIR_B", help="run directory B")
    cmp_.add_argument("--last", type=int, default=200, metavar="K",
                      help="the late-learning measure's last tasks (default %(default)s)")
    cmp_.add_argument("--json", action="store_true", help="print JSON instead of text")


def _bench_parser(sub, fmt) -> None:
    """`pblrl bench`'s flags."""
    b = sub.add_parser("bench", help="throughput per task family: env steps, loop, compile",
                       description="Measure, per task family: bare env steps/s against a "
                                   "reference (gymnax / gymnasium) where installed; the loop's "
                                   "env steps/s, tasks/s, peak RSS and CPU% at each seed count "
                                   "(a subprocess each); compile time cold and warm, and the "
                                   "warm start to the first task (docs/RUNNER.md).",
                       epilog=BENCH_EPILOG, formatter_class=fmt)
    b.add_argument("--env", action="extend", nargs="+", metavar="NAME",
                   help="task families (repeatable, or comma-separated; default cartpole-goal, "
                        "or the --config's env)")
    b.add_argument("--method", metavar="M", help="method (default pblrl, or the --config's)")
    b.add_argument("--config", metavar="CONFIG",
                   help="experiment YAML for the config (its seeds/tasks/chunk are ignored)")
    b.add_argument("--set", dest="overrides", action="extend", nargs="+", default=[],
                   metavar="KEY=VALUE", help="override a config key, as in `pblrl run`")
    b.add_argument("--seeds", type=int, nargs="+", metavar="S",
                   help="seed counts of the loop runs (default 1 10 100)")
    b.add_argument("--tasks", type=int, metavar="T", help="tasks per loop run (default 20)")
    b.add_argument("--chunk", type=int, metavar="K", help="tasks per jitted call (default T)")
    b.add_argument("--seed-groups", metavar="G",
                   help="seed groups of the loop runs, an integer or auto (default auto, as pblrl "
                        "run; G applies "
                        "to seed counts it divides, 1 elsewhere)")
    b.add_argument("--env-batch", type=int, metavar="B",
                   help="envs of the bare-step scan (default 1024; fewer for slow families)")
    b.add_argument("--env-steps", type=int, metavar="N",
                   help="steps of the bare-step scan (default 300)")
    b.add_argument("--quick", action="store_true",
                   help="one seed count (the fewest), 2 tasks in chunks of 1, small batches "
                        "(for tests)")
    b.add_argument("--json", action="store_true",
                   help="print one JSON object with every figure instead of tables")
    b.add_argument("--quiet", action="store_true", help="no progress messages on stderr")
    b.add_argument("--cache-dir", metavar="DIR",
                   help="persistent compilation cache of the loop runs (default as `pblrl run`; "
                        "'off' disables it); cold/warm compile always use a fresh one")


BENCH_EPILOG = """\
examples:
  pblrl bench                                     # cartpole-goal: 1, 10, 100 seeds x 20 tasks
  pblrl bench --env cartpole-goal cartpole-mass --seeds 1 10 --json
  pblrl bench --env lunarlander-goal --seed-groups auto   # slow families: only when asked
  pblrl bench --config experiments/fig2a.yaml --method maml --tasks 50
  pblrl bench --quick --json                      # a smoke test (one compile in all)

Each loop run and each compile run is a fresh subprocess (its own peak RSS and CPU%). Timings
vary with the machine's load (the table's header gives the load average).
"""


MERGE_EPILOG = """\
examples:
  pblrl run experiments/fig2a.yaml --seed-ids 0:5 --seed-groups 1 --out runs/job0   # job 0
  pblrl run experiments/fig2a.yaml --seed-ids 5:10 --seed-groups 1 --out runs/job1  # job 1
  pblrl merge runs/fig2a runs/job0 runs/job1   # = seeds 0:10 with --seed-groups 2, bit for bit

Refused (one line, nothing written) unless the runs share their config but the seed range,
their seeds per seed group and their tasks done, and their ranges neither overlap nor leave
a gap. Checkpoints are merged at every step all runs keep.
"""


EXPORT_EPILOG = """\
examples:
  pblrl export runs/default --csv default.csv
  pblrl export runs/fig6a --parquet fig6a.parquet     # a sweep: the `run` column is N=25, ...
  pblrl export runs/default | head                      # CSV on stdout
In Python: pblrl_jax.viz.export.metrics_frame("runs/fig6a") returns the same table as a DataFrame.
"""


CERTIFY_EPILOG = """\
examples:
  pblrl certify runs/default                      # 1000 held-out tasks per seed
  pblrl certify runs/fig2a/pblrl --tasks 2000 --delta 0.05
  pblrl certify runs/default --step 100 --json    # an older checkpoint
  pblrl certify runs/default --all --tasks 200    # every kept checkpoint, same held-out tasks
  pblrl certify runs/default --all --union        # ... each at delta / K: all hold together
  pblrl certify runs/protocol --span 500,1000 --span-samples 100  # spans of your choice
  pblrl certify runs/protocol --joint             # all seeds in one statement

Writes DIR/certificate.json (the latest call) and DIR/certificates/<tasks done>.json (one per
certified checkpoint); `pblrl plot DIR` then marks the held-out cost at each certified meta update
on the bounds figure.
"""

RENDER_EPILOG = """\
examples:
  pblrl render runs/default --out default.gif                  # seed 0, mean theta, a new task
  pblrl render runs/default --seed 2 --task 199 --out t199.gif # the last task seed 2 trained on
  pblrl render runs/fig4/pblrl --theta sample --key 3 --frames 100 --out lander.gif
  pblrl render runs/fig5/pblrl --horizon 100 --out swimmer.gif # MUJOCO_GL=egl unless set

A MAML run renders its meta-parameters phi (--theta mean); single_task its P_init.
"""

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


def _logger_flag(p: argparse.ArgumentParser, resume: bool = False) -> None:
    p.add_argument("--logger", nargs="+", metavar="NAME",
                   help="experiment tracking into DIR/tracking/: tensorboard, wandb (offline "
                        "unless WANDB_MODE says otherwise), csv; "
                        + ("replaces the run's own logger: for this session" if resume else
                           "overrides the YAML's logger:"))


def _distributed_flags(p: argparse.ArgumentParser) -> None:
    d = p.add_argument_group("several processes (jax.distributed)")
    d.add_argument("--distributed", action="store_true",
                   help="join a multi-process run (jax.distributed.initialize: SLURM, Open MPI "
                        "or JAX_COORDINATOR_ADDRESS/JAX_NUM_PROCESSES/JAX_PROCESS_ID are read, "
                        "or the flags below); every process runs the same command, the seeds "
                        "(or sweep points) are sharded over all their devices, process 0 "
                        "writes the output directory")
    d.add_argument("--coordinator", metavar="HOST:PORT", help="process 0's address")
    d.add_argument("--num-processes", type=int, metavar="P", help="processes in all")
    d.add_argument("--process-id", type=int, metavar="I", help="this process, 0..P-1")


def _initialize(a) -> None:
    """--distributed: `devices.initialize_distributed` with the flags given (None: detected)."""
    given = (a.coordinator, a.num_processes, a.process_id)
    if not a.distributed:
        if any(v is not None for v in given):
            from pblrl_jax.runs.errors import ConfigError

            raise ConfigError("--coordinator, --num-processes and --process-id need "
                              "--distributed")
        return
    from pblrl_jax.runs import devices

    kw = {k: v for k, v in zip(("coordinator_address", "num_processes", "process_id"), given)
          if v is not None}
    try:
        devices.initialize_distributed(**kw)
    except Exception as e:  # a wrong address, an id out of range, no cluster found
        from pblrl_jax.runs.errors import ConfigError

        raise ConfigError(f"--distributed: jax.distributed.initialize failed: "
                          f"{' '.join(str(e).split())[:300]}") from None


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quiet", action="store_true", help="no progress bar or messages")
    p.add_argument("--cache-dir", metavar="DIR",
                   help="persistent JAX compilation cache (default $PBLRL_JAX_CACHE or "
                        "~/.cache/pblrl-jax/jax; 'off' disables it)")
    p.add_argument("--no-plot", action="store_true", help="do not write plots/ at the end")


def _settings(a) -> dict:
    """The typed run flags, passed to the config as they are (no string round trip)."""
    from pblrl_jax.runs.runformat import RUN_DEFAULTS

    out = {k: getattr(a, k, None) for k in (*RUN_DEFAULTS, "logger")}
    if out.get("chunk") is not None and out.get("checkpoint_every") is None:
        out["checkpoint_every"] = out["chunk"]
    return {k: v for k, v in out.items() if v is not None}


def _run(a) -> int:
    from pblrl_jax.runs import compilation_cache

    _initialize(a)
    from pblrl_jax.commands import run

    compilation_cache.setup(a.cache_dir)
    outs = run.start(a.config, out=a.out, overrides=a.overrides, settings=_settings(a),
                     overwrite=a.overwrite, quiet=a.quiet, plot=not a.no_plot,
                     resume_if_exists=a.resume_if_exists)
    _report(outs, a.quiet)
    return 0


def _resume(a) -> int:
    from pblrl_jax.runs import compilation_cache

    _initialize(a)
    from pblrl_jax.commands import run

    compilation_cache.setup(a.cache_dir)
    outs = run.resume(a.dir, quiet=a.quiet, step=a.step, plot=not a.no_plot,
                      repair=a.repair, logger=a.logger)
    _report(outs, a.quiet)
    return 0


def _report(outs, quiet: bool) -> None:
    from pblrl_jax.runs import devices

    if quiet or not devices.is_primary():
        return
    for o in outs:
        if o.status == "finished":
            print(f"{o.run_dir}: finished {o.tasks_done} tasks ({o.run_s:.1f} s running, "
                  f"{o.compile_s:.1f} s compiling in total); see {o.run_dir}/summary.json")


def _plot(a) -> int:
    from pblrl_jax.viz import plotting

    try:
        paths = plotting.plot_dirs(a.dirs, a.out, ema_weight=a.ema, band=a.band,
                                   title=a.title)
    except (OSError, ValueError) as e:
        print(f"pblrl: error: {_os_message(e) if isinstance(e, OSError) else e}",
              file=sys.stderr)
        return 2
    for path in paths:
        print(path)
    return 0


def _merge(a) -> int:
    from pblrl_jax.commands import merge

    merge.merge(a.out, a.dirs, overwrite=a.overwrite, quiet=a.quiet, plot=not a.no_plot)
    return 0


def _info(a) -> int:
    from pblrl_jax.commands import info

    from pblrl_jax.runs.errors import RunDirError

    text, damage = info.report(a.dir, as_json=a.json)
    print(text, flush=True)
    if damage:  # the report is printed whole; the damage is the error
        raise RunDirError(damage[0])
    return 0


def _compare(a) -> int:
    from pblrl_jax.runs import rundir
    from pblrl_jax.commands import info
    from pblrl_jax.runs.errors import ConfigError

    if a.last < 1:
        raise ConfigError(f"--last={a.last} is invalid: allowed an integer >= 1")
    d = info.compare(a.dir_a, a.dir_b, a.last)
    print(rundir.to_json(d) if a.json else info.format_compare(d))
    return 0


def _certify(a) -> int:
    from pblrl_jax.runs import compilation_cache, rundir
    from pblrl_jax.commands import certify

    compilation_cache.setup(a.cache_dir)
    if a.union and not a.all:
        from pblrl_jax.runs.errors import ConfigError

        raise ConfigError("--union applies to --all (one checkpoint is one window: K = 1)")
    spans = certify.parse_spans(a.span)
    opts = dict(n_tasks=a.tasks, delta=a.delta, samples=a.samples, spans=spans,
                span_samples=a.span_samples, span_episodes=a.span_episodes, joint=a.joint,
                seed_groups=a.seed_groups)
    if a.all:
        certs = certify.certify_all(a.dir, union=a.union, **opts)
    else:
        certs = [certify.certify_dir(a.dir, step=a.step, **opts)]
    if a.json:
        print(rundir.to_json([s for c in certs for s in c["seeds"]]))
    else:
        print("\n\n".join(certify.format_certificate(c) for c in certs))
        print(f"written to {os.path.join(a.dir, rundir.CERTIFICATE_FILE)} and "
              f"{os.path.join(a.dir, rundir.CERTIFICATES_DIR)}/")
    return 0


def _render(a) -> int:
    # MuJoCo picks its OpenGL platform when it is imported: an offscreen one (EGL) unless the
    # user chose (osmesa, glfw); without a working one Swimmer falls back to a 2-D drawing.
    if sys.platform.startswith("linux"):  # "egl" is not a valid value elsewhere
        os.environ.setdefault("MUJOCO_GL", "egl")
    from pblrl_jax.runs import compilation_cache, rundir
    from pblrl_jax.commands import render

    compilation_cache.setup(a.cache_dir)
    r = render.render_dir(a.dir, a.out, seed=a.seed, task=a.task, theta=a.theta,
                          horizon=a.horizon, frames=a.frames, fps=a.fps, step=a.step, key=a.key)
    print(rundir.to_json(r) if a.json else render.format_result(r))
    return 0


def _export(a) -> int:
    from pblrl_jax.viz import export

    fmt, out = ("parquet", a.parquet) if a.parquet else ("csv", a.csv or "-")
    rows = export.write(a.dir, out, fmt)
    if out != "-":
        print(f"{rows} rows written to {out}")
    return 0


def _bench(a) -> int:
    from pblrl_jax.runs import rundir
    from pblrl_jax.commands import bench

    def say(msg: str) -> None:
        if not a.quiet:
            print(f"pblrl bench: {msg}", file=sys.stderr, flush=True)

    with bench.stdout_to_stderr():  # libraries print on import; stdout holds the report alone
        plan = bench.make_plan(a.env, method=a.method, config_path=a.config,
                               overrides=a.overrides, seeds=a.seeds, tasks=a.tasks,
                               chunk=a.chunk, seed_groups=a.seed_groups, env_batch=a.env_batch,
                               env_steps=a.env_steps, quick=a.quick, cache_dir=a.cache_dir)
        result = bench.bench(plan, say=say)
    print(rundir.to_json(result) if a.json else bench.format_report(result))
    return 0


def _sweep(a) -> int:
    _initialize(a)  # before anything starts a JAX backend
    from pblrl_jax.runs import compilation_cache
    from pblrl_jax.commands import sweep
    from pblrl_jax.runs.errors import ConfigError
    from pblrl_jax.runs.sweep import parse_grid

    compilation_cache.setup(a.cache_dir)
    try:
        grid = parse_grid(a.grid)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    sweep.sweep_to_dir(a.config, grid, out=a.out, overrides=a.overrides, settings=_settings(a),
                       overwrite=a.overwrite, quiet=a.quiet, plot=not a.no_plot)
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    from pblrl_jax.runs.errors import PblrlError

    a = _parser().parse_args(argv)
    try:
        return {"run": _run, "resume": _resume, "plot": _plot, "info": _info,
                "certify": _certify, "sweep": _sweep, "export": _export,
                "bench": _bench, "compare": _compare, "merge": _merge,
                "render": _render}[a.command](a)
    except PblrlError as e:
        _quiet_teardown()
        print(f"pblrl: error: {e}" if e.exit_code == 2 else f"pblrl: {e}", file=sys.stderr)
        return e.exit_code
    except BrokenPipeError:  # e.g. `pblrl info DIR | head`
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        return 0
    except KeyboardInterrupt as e:  # a second signal (commands.run.Abort), or Ctrl-C outside
        import signal

        _quiet_teardown()
        signum = getattr(e, "signum", signal.SIGINT)
        print(f"pblrl: aborted by {signal.Signals(signum).name} (the last checkpoint is intact; "
              "`pblrl resume` continues)", file=sys.stderr)
        return 128 + signum
    except OSError as e:  # an unwritable --out, a read-only plot path, ...
        _quiet_teardown()
        print(f"pblrl: error: {_os_message(e)}", file=sys.stderr)
        return 2
    except Exception as e:
        _peer_failed(e)
        raise


def _peer_failed(e: Exception) -> None:
    """In a multi-process run, a collective that fails means another process died or failed:
    one line, and exit at once (before JAX's distributed client aborts this process with a
    stack trace of its own). Elsewhere: nothing (the error is raised as it is)."""
    from pblrl_jax.runs import devices

    try:
        multi = devices.multi_process()
    except Exception:  # pragma: no cover
        multi = False
    if not multi:
        return
    import jax

    text = " ".join(str(e).split())[:200]
    print(f"pblrl: error: process {jax.process_index()}: another process of the distributed run "
          f"failed or died ({type(e).__name__}: {text}); the last checkpoint is intact: run "
          "`pblrl resume DIR --distributed` on every process", file=sys.stderr, flush=True)
    os._exit(1)


def _os_message(e: OSError) -> str:
    where = f"{e.filename}: " if getattr(e, "filename", None) else ""
    return f"{where}{e.strerror or e}"


def _quiet_teardown() -> None:
    """After an error, orbax/tensorstore callbacks may still hit a closed asyncio loop and print
    tracebacks at exit: drop exactly those, so our one line is the last thing printed."""
    try:
        from pblrl_jax.runs.checkpoint import mute_closed_loop_noise

        mute_closed_loop_noise()
    except Exception:  # pragma: no cover
        pass


if __name__ == "__main__":
    sys.exit(main())
