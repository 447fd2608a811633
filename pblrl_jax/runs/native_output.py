"""The native (C/C++) output of a multi-process run kept apart from pblrl's own: gloo's
`[Gloo] Rank i is connected to ...`, gRPC's and absl's log lines are written by the libraries
straight to file descriptors 1 and 2, which `install` points at a pipe read by a thread:
nothing of theirs reaches stdout; on stderr gloo's connection notices and absl's INFO lines
are dropped, the rest passes as it is, or under `--quiet` all but fatal ones (absl's `F`
lines, a stack trace). Python's `sys.stderr` (pblrl's
messages, progress bar, tracebacks) writes to a copy of the original descriptor 2, and
`sys.stdout` to a copy of 1 where it was descriptor 1 itself (else it is left as it is: the
command's output routed by `console.routed`)."""

from __future__ import annotations

import io
import os
import re
import sys
import threading

# A line of a library's log: gloo's, or absl's "I1222 11:11:09.662213   29698 file.cc:289] ...".
NOISE = re.compile(rb"^\s*(\[Gloo\]|[IWE]\d{4} \d\d:\d\d:\d+\.\d+\s+\d+\s+\S+:\d+\])")
# What is dropped even without --quiet: gloo's connection notice, absl's INFO lines.
CHATTER = re.compile(rb"^\s*(\[Gloo\] Rank \d+ is connected|I\d{4} \d\d:\d\d:\d+\.\d+\s)")

_installed = False


def _reopen(stream, fd: int):
    return io.TextIOWrapper(io.FileIO(fd, "w", closefd=True),
                            encoding=getattr(stream, "encoding", None) or "utf-8",
                            errors=getattr(stream, "errors", None) or "strict",
                            line_buffering=True)


def _fd_of(stream):
    try:
        return stream.fileno()
    except (AttributeError, OSError, ValueError):
        return None


def _pump(read_fd: int, out_fd: int, quiet: bool) -> None:
    rest = b""
    while True:
        try:
            data = os.read(read_fd, 65536)
        except OSError:
            return
        if not data:
            return
        lines = (rest + data).split(b"\n")
        rest = lines.pop()
        keep = [x for x in lines if not (CHATTER.match(x) or quiet and NOISE.match(x))]
        if keep:
            try:
                os.write(out_fd, b"\n".join(keep) + b"\n")
            except OSError:
                return


def install(quiet: bool) -> None:
    """Native writes to fds 1 and 2 go through the filter from now on (once per process)."""
    global _installed
    if _installed:
        return
    _installed = True
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:
            pass
    try:
        err_fd = os.dup(2)
        out_fd = os.dup(1) if _fd_of(sys.stdout) == 1 else None
    except OSError:  # no descriptors 1 and 2 (a daemon): nothing to keep apart
        return
    sys.stderr = _reopen(sys.stderr, err_fd)
    if out_fd is not None:
        sys.stdout = _reopen(sys.stdout, out_fd)
    read_fd, write_fd = os.pipe()
    os.dup2(write_fd, 1)
    os.dup2(write_fd, 2)
    os.close(write_fd)
    threading.Thread(target=_pump, args=(read_fd, os.dup(err_fd), quiet),
                     name="pblrl-native-output", daemon=True).start()
