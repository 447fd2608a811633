"""The flags several commands share, each defined once: `--seed-groups`'s type, `--logger`,
the multi-process group (and `initialize`, which reads it), `--quiet / --cache-dir / --no-plot`,
the typed run settings handed to the experiment file, and the end-of-run plot hook."""

from __future__ import annotations

import argparse


def seed_groups(text: str):
    """--seed-groups: "auto" or an integer >= 1 (checked against the seeds by the config)."""
    from pblrl_jax.runs import seed_groups as seed_groups_mod

    v = seed_groups_mod.parse(text)
    if v is None:
        raise argparse.ArgumentTypeError(f"{text!r} is invalid: allowed an integer >= 1 or auto")
    return v


def logger_flag(p: argparse.ArgumentParser, resume: bool = False) -> None:
    p.add_argument("--logger", nargs="+", metavar="NAME",
                   help="experiment tracking into DIR/tracking/: tensorboard, wandb (offline "
                        "unless WANDB_MODE says otherwise), csv; "
                        + ("replaces the run's own logger: for this session" if resume else
                           "overrides the YAML's logger:"))


def distributed_flags(p: argparse.ArgumentParser) -> None:
    d = p.add_argument_group("several processes (jax.distributed)")
    d.add_argument("--distributed", action="store_true",
                   help="join a multi-process run (jax.distributed.initialize: SLURM, Open MPI "
                        "or JAX_COORDINATOR_ADDRESS/JAX_NUM_PROCESSES/JAX_PROCESS_ID are read, "
                        "or the flags below); every process runs the same command, the seeds "
                        "(or sweep points) are sharded over all their devices, process 0 "
                        "writes the output directory")
    d.add_argument("--coordinator", metavar="HOST:PORT",
                   help="process 0's address; its coordinator listens on that host only")
    d.add_argument("--num-processes", type=int, metavar="P", help="processes in all")
    d.add_argument("--process-id", type=int, metavar="I", help="this process, 0..P-1")
    d.add_argument("--coordinator-bind", metavar="HOST",
                   help="where process 0's coordinator listens instead, e.g. 0.0.0.0 (every "
                        "interface: for hosts that reach process 0 by another address); also "
                        "$PBLRL_COORDINATOR_BIND")
    d.add_argument("--init-timeout", type=float, metavar="S",
                   help="seconds for every process to join and agree (default 60)")
    d.add_argument("--peer-timeout", type=float, metavar="S",
                   help="seconds a process waits for a live peer at a collective before all "
                        "stop (default 30; compiling does not count); a dead peer stops all in "
                        "about 5 s")


def initialize(a) -> None:
    """--distributed: `devices.initialize_distributed` with the flags given (None: detected),
    the launch checked against the other processes' (`launch.identity_of` the flags)."""
    from pblrl_jax.runs.errors import ConfigError

    names = ("coordinator", "num_processes", "process_id", "coordinator_bind", "init_timeout",
             "peer_timeout")
    given = {k: getattr(a, k, None) for k in names}
    if not a.distributed:
        if any(v is not None for v in given.values()):
            raise ConfigError("--coordinator, --num-processes, --process-id, --coordinator-bind, "
                              "--init-timeout and --peer-timeout need --distributed")
        return
    from pblrl_jax.runs import devices, launch

    kw = {k: v for k, v in (("init_timeout", given["init_timeout"]),
                            ("peer_timeout", given["peer_timeout"])) if v is not None}
    try:
        devices.initialize_distributed(given["coordinator"], given["num_processes"],
                                       given["process_id"], bind=given["coordinator_bind"],
                                       quiet=a.quiet, identity=launch.identity_of(vars(a)), **kw)
    except ConfigError:
        raise
    except Exception as e:  # a wrong address, no cluster found, ...
        raise ConfigError(f"--distributed: joining the run failed: "
                          f"{' '.join(str(e).split())[:300]}") from None


def start_jax(a) -> None:
    """What a command does before anything starts a JAX backend: joins the processes of a
    --distributed run (`initialize`; a command without those flags has none), then turns on
    the persistent compilation cache (--cache-dir)."""
    from pblrl_jax.runs import compilation_cache

    if hasattr(a, "distributed"):
        initialize(a)
    compilation_cache.setup(a.cache_dir)


def overrides_flag(p: argparse.ArgumentParser, help: str) -> None:
    """--set KEY=VALUE (repeatable) into `a.overrides`, as `run` and `sweep` take it."""
    p.add_argument("--set", dest="overrides", action="extend", nargs="+", default=[],
                   metavar="KEY=VALUE", help=help)


def common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quiet", action="store_true", help="no progress bar or messages")
    p.add_argument("--cache-dir", metavar="DIR",
                   help="persistent JAX compilation cache (default $PBLRL_JAX_CACHE or "
                        "~/.cache/pblrl-jax/jax; 'off' disables it)")
    p.add_argument("--no-plot", action="store_true", help="do not write plots/ at the end")


def settings(a) -> dict:
    """The typed run flags, passed to the config as they are (no string round trip)."""
    from pblrl_jax.runs.runformat import RUN_DEFAULTS

    out = {k: getattr(a, k, None) for k in (*RUN_DEFAULTS, "logger")}
    if out.get("chunk") is not None and out.get("checkpoint_every") is None:
        out["checkpoint_every"] = out["chunk"]
    return {k: v for k, v in out.items() if v is not None}


def plotter(a):
    """The end-of-run plot hook (`viz.plotting.after_run`), or None under --no-plot."""
    from pblrl_jax.viz import plotting

    return None if a.no_plot else plotting.after_run(a.quiet)


def os_message(e: OSError) -> str:
    """An OSError as one line: the file, then why."""
    where = f"{e.filename}: " if getattr(e, "filename", None) else ""
    return f"{where}{e.strerror or e}"
