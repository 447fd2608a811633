"""Every process of a multi-process run watching the others, so that a lost process stops the
run in seconds with pblrl's one line, never a hang and never JAX's own abort.

- **Launch check** (`record`, `check_records`): what each process was started with (the
  process count and id, the command's identity: its flags and a digest of the files they name,
  the jax version), gathered by the coordinator's rendezvous and compared with every other
  process's before anything is written: a difference is one line naming the process and the
  value.
- **Heartbeat** (`Watch`, a daemon thread): every BEAT_S each process writes a counter, the
  number of collectives it has entered and what it is doing into the store and reads the
  others'. A peer is lost when its counter stands still for DEAD_AFTER_S, or at once when it
  runs on this host and its process is gone; a peer that failed says so itself (`abort`).
- **Deadline**: a process waiting in one of the run's collectives (`collective`: the gathers,
  broadcasts and checkpoint saves) for a peer that is alive but has not reached it stops after
  `peer_timeout` seconds (time the peer spends compiling or preparing, `busy`, does not count),
  and so it does when every process reached the collective but it does not complete.
- **Stop** (`stop`): the line `pblrl: error: process I: ...` naming the lost process and the
  command that resumes, then `os._exit(EXIT_LOST)` at once: nothing more is written (every
  file of a run is written atomically and a checkpoint is renamed into place complete, so this
  is as safe as kill -9), and no collective or JAX shutdown is waited for.
- **Leaving** (`leave`, at exit): a process that ends (finished, or one error on every
  process) says so and waits for the others to end too, then shuts JAX's client down with
  them; a peer that left while this one waits in a collective stops it at once.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import socket
import sys
import threading
import time
from typing import Optional

EXIT_LOST = 4  # a process stopped because another was lost or missed the deadline
BEAT_S = 0.5
DEAD_AFTER_S = 5.0  # no heartbeat for this long: the peer is lost
LEAVE_WAIT_S = 60.0  # at most this long at exit for the others to end too
PREFIX = "pblrl/"

_watch: Optional["Watch"] = None
_exiting = threading.Lock()
_settings = {"quiet": True}


def configure(quiet: bool) -> None:
    _settings["quiet"] = bool(quiet)


def quiet() -> bool:
    """Whether the run's process 0 says nothing (`--quiet`), as the launch was told."""
    return _settings["quiet"]


def _one_line(e: BaseException, limit: int = 200) -> str:
    text = " ".join(f"{type(e).__name__}: {e}".split())
    return text if len(text) <= limit else text[:limit] + "..."


def host_id() -> str:
    """This host and PID namespace: processes with the same one can see each other's PIDs."""
    parts = [socket.gethostname()]
    for path in ("/proc/sys/kernel/random/boot_id",):
        try:
            parts.append(open(path).read().strip())
        except OSError:
            pass
    try:
        parts.append(os.readlink("/proc/self/ns/pid"))
    except OSError:
        pass
    return "|".join(parts)


def process_ended(pid: int) -> bool:
    """Whether process `pid` of this host has ended (a zombie counts as ended)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True
    except (OSError, IndexError):
        try:
            os.kill(pid, 0)
            return False
        except ProcessLookupError:
            return True
        except OSError:
            return False


# --- the launch check

def file_digest(path: str) -> Optional[str]:
    try:
        with open(path, "rb") as f:
            return hashlib.sha256(f.read()).hexdigest()[:16]
    except OSError:
        return None


def record(num_processes: int, process_id: int, identity: dict) -> dict:
    import jax

    return {"num_processes": num_processes, "process_id": process_id, "pid": os.getpid(),
            "host": socket.gethostname(), "host_id": host_id(), "jax": jax.__version__,
            "identity": identity}


def differences(mine: dict, theirs: dict) -> list[tuple[str, object, object]]:
    """[(what, this process's value, the other's)] that make two launch records disagree."""
    out = []
    for key, name in (("num_processes", "--num-processes"), ("jax", "jax version")):
        if mine.get(key) != theirs.get(key):
            out.append((name, mine.get(key), theirs.get(key)))
    a, b = mine.get("identity", {}), theirs.get("identity", {})
    for key in sorted(set(a) | set(b)):
        if a.get(key) != b.get(key):
            out.append((key, a.get(key), b.get(key)))
    return out


def check_records(mine: dict, records: dict) -> None:
    """Compares every process's launch record ({process id: record}, from the rendezvous)
    with this one's; a ConfigError (one line) naming the first process and value that
    differ."""
    from pblrl_jax.runs.errors import ConfigError

    me = mine["process_id"]
    for j, theirs in sorted(records.items()):
        diffs = differences(mine, theirs) if j != me else []
        if diffs:
            what, a, b = diffs[0]
            raise ConfigError(
                f"process {me}: process {j} was started differently: {what} {b!r} there, "
                f"{a!r} here; every process runs the same command (but --process-id)"
                + (f" (and {len(diffs) - 1} more)" if len(diffs) > 1 else ""))


# --- the heartbeat and the deadline

class Watch:
    """The watching thread of one process (see the module docstring)."""

    def __init__(self, client, me: int, n: int, peer_timeout: float, records: dict):
        self.client, self.me, self.n, self.peer_timeout = client, me, n, float(peer_timeout)
        self.local = {j: int(r["pid"]) for j, r in records.items()
                      if j != me and r.get("host_id") == host_id()}
        self.count = 0
        self.seq = 0  # collectives entered
        self.waits: list = []  # [(seq, what, since, strict)] while in collectives
        self.all_in: dict = {}  # seq -> when every peer was seen at it
        self.busy: Optional[str] = None
        self.state = "run"  # run | leave | abort
        self.lost: Optional[int] = None
        self.late = False  # the lost process missed the deadline (it is alive)
        self.hint = "rerun the same command on every process"
        now = time.monotonic()
        self.seen = {j: {"n": -1, "changed": now, "excused": now, "beat": {}}
                     for j in range(n) if j != me}
        self.halt = threading.Event()
        self.thread = threading.Thread(target=self._loop, name="pblrl-peers", daemon=True)

    # what the main thread tells it

    def beat(self) -> str:
        waits = list(self.waits)  # the main thread changes it
        w = waits[-1] if waits else None
        return json.dumps({"n": self.count, "seq": self.seq, "wait": w[1] if w else None,
                           "busy": self.busy, "state": self.state, "lost": self.lost,
                           "late": self.late})

    # the thread

    def _loop(self) -> None:
        failures = 0
        while not self.halt.wait(BEAT_S):
            try:
                self.count += 1
                self.client.key_value_set(f"{PREFIX}beat/{self.me}", self.beat(),
                                          allow_overwrite=True)
                beats = dict(self.client.key_value_dir_get(f"{PREFIX}beat/"))
                failures = 0
            except Exception as e:
                failures += 1
                if failures * BEAT_S >= DEAD_AFTER_S and self.state == "run":
                    stop(f"the coordinator (the service process 0 started) cannot be reached "
                         f"({_one_line(e, 120)})", None)
                continue
            now = time.monotonic()
            self._update(beats, now)
            if self.state == "run":
                self._judge(now)

    def _update(self, beats: dict, now: float) -> None:
        for j, s in self.seen.items():
            try:
                b = json.loads(beats.get(f"{PREFIX}beat/{j}", "{}"))
            except ValueError:
                b = {}
            s["beat"] = b
            if b.get("n", -1) != s["n"]:
                s["n"], s["changed"] = b.get("n", -1), now
            if b.get("busy") or b.get("wait"):  # compiling, or in a collective itself
                s["excused"] = now

    def gone(self, j: int, now: float) -> Optional[str]:
        """How peer `j` is lost (None: it is not)."""
        s = self.seen[j]
        if j in self.local and process_ended(self.local[j]):
            return "its process ended (killed?)"
        if now - s["changed"] > DEAD_AFTER_S:
            return (f"it sent no heartbeat for {now - s['changed']:.0f} s (killed, stopped, or "
                    "its host is down)")
        return None

    def _judge(self, now: float) -> None:
        for j, s in self.seen.items():
            b = s["beat"]
            if b.get("state") == "abort":
                lost = b.get("lost")
                if lost == self.me:  # others go by this process's own beat from now on
                    return stop(f"process {j} stopped the run, taking this process for lost "
                                "(it was late at a collective: --peer-timeout)", self.me,
                                late=True)
                if lost is None:
                    return stop(f"process {j} failed (its own message says why)", j)
                if b.get("late"):
                    seen = "" if lost == j else f"process {j} saw it first: "
                    return stop(f"process {lost} of {self.n} missed the deadline ({seen}"
                                "--peer-timeout)", lost, late=True)
                return stop(f"process {lost} of {self.n} is lost (process {j} saw it first)",
                            lost)
            waits = list(self.waits)  # the main thread changes it
            if b.get("state") == "leave":
                if waits:
                    return stop(f"process {j} has left the run (its own message says why) "
                                f"while this one waits for it at {waits[-1][1]}", j)
                continue
            how = self.gone(j, now)
            if how:
                return stop(f"process {j} of {self.n} is lost: {how}", j)
        waits = list(self.waits)
        if waits:
            self._deadline(waits[-1], now)

    def _deadline(self, wait: tuple, now: float) -> None:
        """The deadline of the collective this process waits in (`wait`): a peer behind it
        that has done its own work (neither compiling nor in a collective) for `peer_timeout`
        since this one began waiting; or, once every process reached it, `peer_timeout`
        more."""
        seq, what, since, strict = wait
        behind = [j for j, s in self.seen.items() if s["beat"].get("seq", 0) < seq]
        late = [j for j in behind
                if now - max(since, self.seen[j]["excused"]) > self.peer_timeout]
        if late:
            return stop(f"process {late[0]} has not reached {what} within "
                        f"{self.peer_timeout:g} s (--peer-timeout): it is alive but busy with "
                        "its own work (a slow chunk? a stuck process?)", late[0], late=True)
        if not strict:
            return
        if behind:
            self.all_in.pop(seq, None)
            return
        reached = self.all_in.setdefault(seq, now)
        if now - reached > self.peer_timeout:
            stop(f"{what} has not completed within {self.peer_timeout:g} s (--peer-timeout) "
                 "although every process reached it (the network between the processes?)",
                 None)


def start(client, me: int, n: int, peer_timeout: float, records: dict) -> Watch:
    global _watch
    _watch = Watch(client, me, n, peer_timeout, records)
    _watch.thread.start()
    return _watch


def active() -> Optional[Watch]:
    return _watch


def set_hint(hint: str) -> None:
    """The command that continues the run, for the stop line."""
    if _watch is not None:
        _watch.hint = hint


def stop(line: str, lost: Optional[int], late: bool = False) -> None:
    """This process's one line, then its end at once (see the module docstring); the other
    processes learn it from its heartbeat (`abort`). Never returns."""
    w = _watch
    if not _exiting.acquire(blocking=False):
        while True:  # another thread is ending the process
            time.sleep(1)
    me = w.me if w else "?"
    if w is not None:
        w.state, w.lost, w.late = "abort", lost, late
        w.halt.set()
        _publish(w)
    hint = w.hint if w else "rerun the same command on every process"
    text = (f"pblrl: error: process {me}: {line}; this process stops, the run's checkpoints are "
            f"intact: {hint}\n")
    try:
        sys.stderr.flush()
    except Exception:
        pass
    try:
        os.write(sys.stderr.fileno(), text.encode())
    except Exception:
        pass
    os._exit(EXIT_LOST)


def _publish(w: Watch) -> None:
    """The last heartbeat (abort), from a thread of its own so that a dead coordinator cannot
    hold the exit up for more than a second."""
    t = threading.Thread(target=lambda: w.client.key_value_set(
        f"{PREFIX}beat/{w.me}", w.beat(), allow_overwrite=True), daemon=True)
    t.start()
    t.join(1.0)


@contextlib.contextmanager
def collective(what: str, strict: bool = True):
    """Marks the main thread waiting in a collective `what` (every process enters the same
    ones in the same order); `strict`: it completes at once when every process reached it
    (a checkpoint save writes for a while: not strict), and its failure is a lost peer's
    (`failed`: one line, the process ends) rather than an error for the caller."""
    w = _watch
    if w is None:
        yield
        return
    w.seq += 1
    w.waits.append((w.seq, what, time.monotonic(), strict))
    try:
        yield
    except Exception as e:  # gloo's error when a peer died: name the peer, never a traceback
        w.waits.pop()
        if strict or _runtime_error(e):
            failed(e)
        raise
    else:
        w.waits.pop()


def _runtime_error(e: BaseException) -> bool:
    """A JAX runtime error (gloo's, a barrier's) that is not a full disk: in a collective, a
    peer's failure more likely than this process's own."""
    from pblrl_jax.runs.errors import is_disk_full

    return type(e).__name__ in ("JaxRuntimeError", "XlaRuntimeError") and not is_disk_full(e)


@contextlib.contextmanager
def busy(what: str):
    """Marks this process doing local work of unknown length (compiling, process 0's checks
    before a start): the others' deadline does not run while they wait for it."""
    w = _watch
    if w is None:
        yield
        return
    before, w.busy = w.busy, what
    try:
        yield
    finally:
        w.busy = before


def failed(e: BaseException) -> None:
    """The main thread's exception `e` in a multi-process run (a collective that raised, most
    often because a peer died; `cli` calls it for any other error there): waits for the
    heartbeat to name the lost process (its stop ends the process), else stops with `e` as
    this process's own failure. Nothing to do (returns) without a watch."""
    w = _watch
    if w is None or w.state != "run":
        return
    t0 = time.monotonic()
    while time.monotonic() - t0 < DEAD_AFTER_S + 2 * BEAT_S:
        time.sleep(BEAT_S / 2)
    stop(f"this process failed ({_one_line(e)}) and no other process is known lost", None)


def leave(shutdown) -> None:
    """At exit: says this process has ended, waits (at most LEAVE_WAIT_S) for every other
    to end too, then calls `shutdown()` (JAX's client, with the others); if a peer failed,
    was lost or did not end in time, returns without it (`shutdown` would wait for them)."""
    w = _watch
    if w is None or w.state != "run":
        return
    w.state = "leave"
    t0 = time.monotonic()
    ok = False
    while time.monotonic() - t0 < LEAVE_WAIT_S:
        time.sleep(BEAT_S)
        now = time.monotonic()
        states = {j: s["beat"].get("state") for j, s in w.seen.items()}
        if any(x == "abort" or (x != "leave" and w.gone(j, now)) for j, x in states.items()):
            break
        if all(x == "leave" for x in states.values()):
            ok = True
            break
    w.halt.set()
    w.thread.join(2 * BEAT_S)
    if ok:
        shutdown()
