"""The `pblrl` command: the subcommands' dispatch and the exits they end in.

Each subcommand is a module of `pblrl_jax.commands` with `register(subparsers, formatter)`
(its parser and epilog beside its code) and the `main(args)` it binds; only the module of the
command given is imported. While a command runs, stdout holds its own output alone
(`runs.console.routed`: a dependency's prints go to stderr). Errors in configs, run directories
and checkpoints print one line and exit with status 2 (`--debug` or PBLRL_DEBUG=1: the
traceback too); a run stopped by SIGINT/SIGTERM checkpoints and exits with 128 + the signal
number.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import Optional, Sequence

# Subcommand -> its module in pblrl_jax.commands, in the order `pblrl --help` lists them.
COMMANDS = {"run": "run", "resume": "run", "plot": "plot", "certify": "certify",
            "render": "render", "sweep": "sweep", "export": "export", "merge": "merge",
            "info": "info", "compare": "info", "bench": "bench", "list": "list"}


def parser(argv: Sequence[str] = ()) -> argparse.ArgumentParser:
    """The `pblrl` parser: with the subcommand named in `argv`, only its module's parsers;
    otherwise (help, a typo) every command's."""
    fmt = argparse.RawDescriptionHelpFormatter
    p = argparse.ArgumentParser(
        prog="pblrl", formatter_class=fmt,
        description="PAC-Bayes lifelong RL (PB-LRL) in JAX: run, resume, plot and inspect "
                    "experiments.",
        epilog="run `pblrl COMMAND --help` for a command's options and examples")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    named = next((x for x in argv if not x.startswith("-")), None)
    wanted = [COMMANDS[named]] if named in COMMANDS else list(dict.fromkeys(COMMANDS.values()))
    for name in wanted:
        importlib.import_module(f"pblrl_jax.commands.{name}").register(sub, fmt)
    p.add_argument("--debug", action="store_true", help=DEBUG_HELP)
    for command in sub.choices.values():  # `pblrl run ... --debug` as well as `pblrl --debug run`
        command.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                             help=DEBUG_HELP)
    return p


DEBUG_HELP = "on an error, print its traceback after the one line (or set PBLRL_DEBUG=1)"


def main(argv: Optional[Sequence[str]] = None) -> int:
    from pblrl_jax.runs.errors import PblrlError

    from pblrl_jax.runs import console

    argv = sys.argv[1:] if argv is None else list(argv)
    a = parser(argv).parse_args(argv)
    debug = getattr(a, "debug", False) or os.environ.get("PBLRL_DEBUG", "") not in ("", "0")
    try:
        with console.routed():  # stdout holds the command's output alone
            return a.main(a)
    except PblrlError as e:
        _quiet_teardown()
        if debug:
            _print_traceback(e)
        print(f"pblrl: error: {e}" if e.exit_code == 2 else f"pblrl: {e}", file=sys.stderr)
        return e.exit_code
    except BrokenPipeError:  # e.g. `pblrl info DIR | head`
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        return 0
    except KeyboardInterrupt as e:  # a second signal (runs.session.Abort), or Ctrl-C outside
        import signal

        _quiet_teardown()
        signum = getattr(e, "signum", signal.SIGINT)
        print(f"pblrl: aborted by {signal.Signals(signum).name} (the last checkpoint is intact; "
              "`pblrl resume` continues)", file=sys.stderr)
        return 128 + signum
    except OSError as e:  # an unwritable --out, a read-only plot path, ...
        from pblrl_jax.commands.flags import os_message

        _quiet_teardown()
        print(f"pblrl: error: {os_message(e)}", file=sys.stderr)
        return 2
    except Exception as e:
        _peer_failed(e)
        raise


def _peer_failed(e: Exception) -> None:
    """In a multi-process run, a collective that fails means another process died or failed:
    one line, and exit at once (`runs.peers.failed`, which names the lost process; without
    its watch, this generic line). Elsewhere: nothing (the error is raised as it is)."""
    from pblrl_jax.runs import devices

    try:
        multi = devices.multi_process()
    except Exception:  # pragma: no cover
        multi = False
    if not multi:
        return
    from pblrl_jax.runs import peers

    peers.failed(e)  # names the lost process and the command that resumes (never returns)
    import jax

    text = " ".join(str(e).split())[:200]
    print(f"pblrl: error: process {jax.process_index()}: another process of the distributed run "
          f"failed or died ({type(e).__name__}: {text}); the last checkpoint is intact: run "
          "`pblrl resume DIR --distributed` on every process", file=sys.stderr, flush=True)
    os._exit(1)



def _print_traceback(e: BaseException) -> None:
    """--debug: `e`'s traceback with what it was raised from (a one-line error is raised
    `from None`, which hides its cause: shown here)."""
    import traceback

    x = e
    while x is not None:
        x.__suppress_context__ = False
        x = x.__cause__ or x.__context__
    traceback.print_exception(type(e), e, e.__traceback__, file=sys.stderr)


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
