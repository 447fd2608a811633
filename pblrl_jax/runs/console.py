"""The terminal while a `pblrl` command runs: stdout holds the command's own output (its table,
its JSON, its CSV) and nothing else; messages, progress and whatever a dependency prints go to
stderr (MuJoCo's MJX prints "Failed to import warp" on stdout when it is imported).

`routed()` (cli.main holds it around a command) points `sys.stdout`, and file descriptor 1
where it is the process's stdout, at stderr; `result(text)` writes to the real stdout. A
`print` made from a module of `pblrl_jax.commands` also reaches the real stdout (those modules
print results only). `Ticker` is the one line a long step shows on stderr while it waits
(compiling), with its elapsed seconds.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time
from typing import Optional

_REAL: list = []  # the real stdout of each routed() in force, innermost last


def result(text: str = "", end: str = "\n") -> None:
    """Writes a command's output to the real stdout (flushed)."""
    out = _REAL[-1] if _REAL else sys.stdout
    out.write(text + end)
    out.flush()


class _Stderr:
    """What `sys.stdout` is while routed: stderr, except for writes made from a command
    module (`pblrl_jax.commands.*`), which are the command's results."""

    def __init__(self, real):
        self.real = real

    def _target(self):
        caller = sys._getframe(2).f_globals.get("__name__", "")
        return self.real if caller.startswith("pblrl_jax.commands.") else sys.stderr

    def write(self, text: str) -> int:
        return self._target().write(text)

    def flush(self) -> None:
        for s in (self.real, sys.stderr):
            try:
                s.flush()
            except (OSError, ValueError):
                pass

    def isatty(self) -> bool:
        return sys.stderr.isatty()

    def __getattr__(self, name):  # encoding, errors, fileno, ...: stderr's
        return getattr(sys.stderr, name)


def _fd_of(stream) -> Optional[int]:
    try:
        return stream.fileno()
    except (AttributeError, OSError, ValueError):
        return None


@contextlib.contextmanager
def routed():
    """Within it, stdout is the command's alone (see the module doc). When `sys.stdout` is the
    process's file descriptor 1, fd 1 itself is pointed at stderr too (C libraries' prints) and
    the results go to a duplicate of the original; otherwise (a test's capture, a caller's
    redirect) results go to the `sys.stdout` found on entry."""
    old = sys.stdout
    saved, real = None, old
    if _fd_of(old) == 1 and _fd_of(sys.stderr) not in (None, 1):
        try:
            old.flush()
            saved = os.dup(1)
            real = os.fdopen(os.dup(saved), "w", encoding=getattr(old, "encoding", None),
                             errors=getattr(old, "errors", None), closefd=True)
            os.dup2(sys.stderr.fileno(), 1)
        except OSError:  # pragma: no cover - fd 1 closed
            saved, real = None, old
    _REAL.append(real)
    sys.stdout = _Stderr(real)
    try:
        yield real
    finally:
        try:
            sys.stdout.flush()
        except (OSError, ValueError):
            pass
        sys.stdout = old
        _REAL.pop()
        if saved is not None:
            try:
                real.flush()
            except (OSError, ValueError):  # the reader went away (`| head`)
                pass
            os.dup2(saved, 1)
            os.close(saved)
            try:
                real.close()
            except (OSError, ValueError):
                pass


class Ticker:
    """One stderr line, "PREFIX... 3 s", redrawn every `every` seconds from a thread while a
    step runs, then replaced by its final line (`done`). On a terminal the line is redrawn in
    place; elsewhere (a log file) only the final line is written. `quiet`: nothing."""

    def __init__(self, quiet: bool = False, every: float = 1.0):
        self.quiet, self.every = quiet, every
        self._text, self._t0 = "", 0.0
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._lock = threading.Lock()
        self._tty = not quiet and _isatty(sys.stderr)

    def start(self, text: str) -> "Ticker":
        """Shows `text` with the seconds since now (replacing a line still shown)."""
        with self._lock:
            self._text, self._t0 = text, time.perf_counter()
        if self._tty and self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, daemon=True)
            self._thread.start()
        self._draw()
        return self

    def _draw(self) -> None:
        if not self._tty:
            return
        with self._lock:
            if not self._text:
                return
            line = f"{self._text}... {time.perf_counter() - self._t0:.0f} s"
        sys.stderr.write("\r\033[K" + line)
        sys.stderr.flush()

    def _run(self) -> None:
        while not self._stop.wait(self.every):
            self._draw()

    def done(self, line: Optional[str] = None) -> None:
        """Clears the line and writes `line` (if any) in its place; the thread ends."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        with self._lock:
            shown, self._text = self._text, ""
        if self.quiet:
            return
        if self._tty and shown:
            sys.stderr.write("\r\033[K")
        if line is not None:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()


def _isatty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, OSError, ValueError):
        return False
