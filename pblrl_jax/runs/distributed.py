"""The multi-process protocol of a run: process 0 alone writes the run directory and speaks
for all (`say`, `primary_does`), tells the others where the run starts (`StartSync`) and, after
each chunk, whether to checkpoint, run on or stop (`verdict`), and a signal on any process stops
every process after the same chunk (`agreed_stop`). On one process each is the local action."""

from __future__ import annotations

import sys
from typing import Optional

from pblrl_jax.runs import devices, peers
from pblrl_jax.runs.errors import RunDirError


def say(quiet: bool, msg: str) -> None:
    if msg and not quiet and devices.is_primary():  # several processes: process 0 speaks
        print(msg, file=sys.stderr, flush=True)

def primary_does(fn, what: str):
    """`fn()` on process 0 alone (the one that writes the run directory); the other processes
    of a multi-process run wait for it (a collective) and, if it failed, fail with one line.
    On one process: `fn()`."""
    import numpy as np

    if not devices.multi_process():
        return fn()
    if devices.is_primary():
        try:
            with peers.busy(what.removeprefix("to ")):
                out = fn()
        except BaseException:
            devices.broadcast(np.int32(0))
            raise
        devices.broadcast(np.int32(1))
        return out
    if not int(devices.broadcast(np.int32(0))):
        raise RunDirError(f"process 0 failed {what} (its message says why)")
    return None

class StartSync:
    """Process 0's start of a run, shared with the other processes: whether it started, the
    tasks done and the checkpoint to continue from (none: a fresh start); every process then
    restores its own shards of it (`start.shared_start`). One process: nothing to share."""

    def __init__(self):
        self.sent = False

    def ok(self, done: int, step: Optional[int]) -> None:
        """Process 0: the run starts at `done` from the checkpoint at `step` (None: fresh)."""
        import numpy as np

        self.sent = True
        if devices.multi_process():
            devices.broadcast(np.array([1, done, -1 if step is None else step], np.int32))

    def fail(self) -> None:
        """Process 0: the start failed (its error is raised there)."""
        import numpy as np

        if devices.multi_process() and not self.sent:
            self.sent = True
            devices.broadcast(np.array([0, 0, -1], np.int32))

    @staticmethod
    def receive() -> tuple[int, Optional[int]]:
        """Another process: (tasks done, checkpoint step or None) from process 0, or a one-line
        RunDirError."""
        import numpy as np

        ok, done, step = (int(v) for v in devices.broadcast(np.zeros(3, np.int32)))
        if not ok:
            raise RunDirError("process 0 could not start the run (its message says why)")
        return done, (None if step < 0 else step)

# Process 0's verdict on each chunk, told to the other processes (`verdict`).
ABORT, GO, SAVE = 0, 1, 2

def verdict(code: Optional[int] = None) -> int:
    """Process 0's verdict on the chunk just run (SAVE: every process takes part in the
    checkpoint now; GO: run on; ABORT: process 0 raises its error), told to every process (a
    collective): process 0 passes `code`, the others None. One process: `code`."""
    import numpy as np

    if not devices.multi_process():
        return code
    return int(devices.broadcast(np.int32(ABORT if code is None else code)))

def agreed_stop(stop) -> bool:
    """Whether to stop before the next chunk: a signal on this process (`stop.signum`, a
    `session.StopFlag`) or, with several, on any (a collective; every process then stops after
    the same chunk)."""
    import signal as signal_mod

    if devices.multi_process() and devices.any_process(stop.signum is not None):
        stop.signum = stop.signum or signal_mod.SIGTERM
    return stop.signum is not None
