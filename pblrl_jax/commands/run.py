"""`pblrl run` and `pblrl resume`: an experiment file's runs started, or a run (a group) continued
from its checkpoints, through `runs.groups`; plots at the end through `viz.plotting`."""

from __future__ import annotations

from pblrl_jax.commands import flags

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


def register(sub, fmt) -> None:
    """Adds `run` and `resume` to the `pblrl` subparsers."""
    _run_parser(sub, fmt)
    _resume_parser(sub, fmt)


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
    flags.overrides_flag(r, "override a config key (YAML value; dotted keys reach into "
                            "mappings: env_kwargs.s=0.5, episodes.cost=4); repeatable")
    r.add_argument("--chunk", type=int, metavar="K", help="tasks per jitted call")
    r.add_argument("--checkpoint-every", type=int, metavar="K",
                   help="tasks between checkpoints, a multiple of the chunk (default: the chunk)")
    r.add_argument("--keep", type=int, metavar="K", help="checkpoints kept (default 3)")
    r.add_argument("--seed-groups", type=flags.seed_groups, metavar="G",
                   help="run the seeds in G equal groups from threads, at most one per core "
                        "(default auto: groups of ~5 seeds, at least one per core; 1 is one "
                        "call; G > 1 equals it up to float rounding)")
    r.add_argument("--seed-ids", metavar="A:B",
                   help="run seeds A..B-1 only, each with the stream it has in a run of >= B "
                        "seeds (one job of an array; overrides seeds; `pblrl merge` joins the "
                        "jobs' run directories)")
    r.add_argument("--overwrite", action="store_true",
                   help="replace an existing run directory (otherwise refused)")
    flags.logger_flag(r)
    r.add_argument("--resume-if-exists", action="store_true",
                   help="if DIR holds this experiment's run, continue it as `pblrl resume DIR` "
                        "(another config there is refused); else start it: for requeued jobs")
    flags.common(r)
    flags.distributed_flags(r)
    r.set_defaults(main=run)


def _resume_parser(sub, fmt) -> None:
    """`pblrl resume`'s flags."""
    s = sub.add_parser("resume", help="continue a stopped run from its last checkpoint",
                       description="Continue a run (or every unfinished run of a group) from "
                                   "its latest checkpoint.",
                       epilog=RESUME_EPILOG, formatter_class=fmt)
    s.add_argument("dir", metavar="DIR", help="run or group directory")
    s.add_argument("--step", type=int, metavar="TASKS",
                   help="resume from the checkpoint taken after TASKS tasks (default: latest)")
    flags.logger_flag(s, resume=True)
    s.add_argument("--repair", action="store_true",
                   help="recompute damaged, missing or doubled metrics chunks from the last "
                        "checkpoint before the damage (bit-identical), then continue")
    flags.common(s)
    flags.distributed_flags(s)
    s.set_defaults(main=resume)


def run(a) -> int:
    from pblrl_jax.runs import groups

    flags.start_jax(a)
    outs = groups.run_experiment(a.config, out=a.out, overrides=a.overrides,
                                 settings=flags.settings(a), overwrite=a.overwrite,
                                 quiet=a.quiet, plot=flags.plotter(a),
                                 resume_if_exists=a.resume_if_exists)
    _report(outs, a.quiet)
    return 0


def resume(a) -> int:
    from pblrl_jax.runs import groups

    flags.start_jax(a)
    outs = groups.resume(a.dir, quiet=a.quiet, step=a.step, plot=flags.plotter(a),
                         repair=a.repair, logger=a.logger)
    _report(outs, a.quiet)
    return 0


def _report(outs, quiet: bool) -> None:
    from pblrl_jax.runs import console, devices

    if quiet or not devices.is_primary():
        return
    for o in outs:
        if o.status == "finished":
            console.result(f"{o.run_dir}: finished {o.tasks_done} tasks ({o.run_s:.1f} s running, "
                  f"{o.compile_s:.1f} s compiling in total); see {o.run_dir}/summary.json")
