"""The coordinator of a multi-process run, in a small process of its own that process 0
starts (`start`), not inside process 0:

- at HOST:PORT (`--coordinator`) pblrl's own rendezvous: each process sends how it was started
  (`peers.record`) and waits (`rendezvous`); a process count that is not process 0's, an id out
  of range or given twice is answered at once with one line to every process, and once all P
  have come each gets every record (`peers.check_records` compares them) and the port of
  JAX's coordination service. Nothing of JAX's is started before the launch is known to be
  consistent, because any failure of JAX's client to join aborts its process (a fatal log
  line and a stack trace, not an exception);
- on a free port of the same host, JAX's coordination service (the processes' clients, gloo's
  rendezvous and orbax's barriers talk to it). Outside process 0, it outlives process 0: when
  process 0 dies the others' clients still reach it, so they stop with pblrl's line instead
  of JAX's client aborting them at once.

The process (`python -m pblrl_jax.runs.coordinator HOST:PORT P HEARTBEAT_S`) says `ready`
(or `error ...`) on its stdout, then reads its stdin until process 0 says `done` or ends, and
ends once every process has said `bye` at the rendezvous (`bye`: its client has shut down; a
client still polling a service that went away aborts its process), or GRACE_S later (after a
loss the others end without a client shutdown, within seconds). It ignores SIGINT and SIGTERM (a stop on
Ctrl-C or a job's SIGTERM checkpoints through it) and runs in a session of its own, so a
terminal's Ctrl-C never reaches it. Also what a coordinator address is (`split_address`),
where it listens (`bind_host`) and the check that it can (`check_bindable`).
"""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time

from pblrl_jax.runs.errors import ConfigError

GRACE_S = 15.0  # longer than the others take to see process 0 gone (peers.DEAD_AFTER_S)
BIND_ENV = "PBLRL_COORDINATOR_BIND"  # where the coordinator listens, as --coordinator-bind


def split_address(text: str, what: str = "--coordinator") -> tuple[str, int]:
    """("host", port) of "HOST:PORT" ("[v6]:PORT" too); a one-line ConfigError otherwise."""
    host, sep, port = str(text).strip().rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"{what} {text!r} is invalid: allowed HOST:PORT with a port "
                          "1..65535 (e.g. 127.0.0.1:12345, node001:12345, [::1]:12345)")
    return host, int(port)


def join_address(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def bind_host(coordinator_host: str, given: str | None, detected: bool) -> str:
    """Where the coordinator listens: `given` (--coordinator-bind, else $PBLRL_COORDINATOR_BIND,
    else JAX's $JAX_COORDINATOR_BIND_ADDRESS), else the coordinator's own host when it was
    given (loopback stays loopback), else every interface (an address a cluster's environment
    gave: the processes reach it from other hosts)."""
    given = given or os.environ.get(BIND_ENV) or os.environ.get("JAX_COORDINATOR_BIND_ADDRESS")
    if given:
        text = given.strip()
        if text.startswith("[") and "]" in text:  # [v6] or [v6]:PORT
            return text[1:text.index("]")]
        if text.count(":") == 1:  # HOST:PORT: the port is the coordinator's
            return text.split(":")[0]
        return text
    return "::" if detected else coordinator_host


def _resolve(host: str) -> list[tuple]:
    try:
        return socket.getaddrinfo(host or None, None, type=socket.SOCK_STREAM,
                                  flags=socket.AI_PASSIVE)
    except socket.gaierror as e:
        raise ConfigError(f"the coordinator's host {host!r} does not resolve: {e.strerror}") \
            from None


def check_bindable(host: str, port: int) -> str:
    """The address the coordinator will listen on (an IP literal), after checking that a
    socket binds it now; a one-line ConfigError naming the address and why otherwise."""
    family, _, _, _, addr = _resolve(host)[0]
    ip = addr[0]
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if family == socket.AF_INET6 and ip == "::":
                s.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 0)
            s.bind((ip, port))
            s.listen(1)
        except OSError as e:
            why = e.strerror or str(e)
            hint = ("another program listens there (an earlier run's coordinator releases it "
                    f"{GRACE_S:g} s after that run stopped): choose another port" if
                    e.errno == 98 else "the address is not one of this host's: --coordinator "
                    "names process 0's host, or give --coordinator-bind")
            raise ConfigError(f"process 0 cannot listen on {join_address(ip, port)} for the "
                              f"coordinator: {why}; {hint}") from None
    return ip


def start(bind_ip: str, port: int, num_processes: int, heartbeat_s: int,
          timeout_s: float) -> subprocess.Popen:
    """Starts the coordinator process (the rendezvous at bind_ip:port, JAX's service on a free
    port of bind_ip, for `num_processes` processes) and waits (at most `timeout_s`) for it to
    say it is ready; a one-line ConfigError otherwise. Keep the returned process:
    `finish(proc)` once every client has shut down."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "pblrl_jax.runs.coordinator", join_address(bind_ip, port),
         str(num_processes), str(int(heartbeat_s))],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
        start_new_session=True, close_fds=True)
    ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
    line = proc.stdout.readline().decode(errors="replace").strip() if ready else ""
    if line != "ready":
        proc.kill()
        why = line[len("error "):] if line.startswith("error ") else (
            f"it did not start within {timeout_s:g} s (--init-timeout)" if not ready else
            "it exited")
        raise ConfigError(f"process 0 could not start the coordinator on "
                          f"{join_address(bind_ip, port)}: {why}")
    return proc


def bye(host: str, port: int, me: int) -> None:
    """Tells the coordinator that this process's client has shut down (it ends once every
    process has said so: a client still polling a service that went away aborts)."""
    try:
        with socket.create_connection((host, port), timeout=2.0) as conn:
            conn.sendall((json.dumps({"bye": me}) + "\n").encode())
    except OSError:
        pass


def finish(proc: subprocess.Popen) -> None:
    """Tells the coordinator process that process 0 is done (it ends once every process has
    said `bye`, at most GRACE_S later)."""
    try:
        proc.stdin.write(b"done\n")
        proc.stdin.flush()
    except (OSError, ValueError):
        pass


def _free_port(ip: str) -> int:
    family = socket.AF_INET6 if ":" in ip else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.bind((ip, 0))
        return s.getsockname()[1]


def _send(conn: socket.socket, message: dict) -> None:
    try:
        conn.sendall((json.dumps(message) + "\n").encode())
    except OSError:
        pass


class Rendezvous:
    """The coordinator's side of the rendezvous (see the module docstring), one thread a
    process."""

    def __init__(self, num_processes: int, service_port):
        self.n, self.port = num_processes, service_port
        self.up = threading.Event()  # JAX's service runs (or failed: `error`)
        self.records: dict = {}
        self.conns: dict = {}
        self.error = None
        self.started = False
        self.lock = threading.Lock()
        self.service = None  # JAX's, held here while the process lives
        self.byes: set = set()  # processes whose client has shut down
        self.all_gone = threading.Event()

    def fail(self, message: str) -> None:
        self.error = message
        for conn in self.conns.values():
            _send(conn, {"error": message})

    def judge(self, r: dict) -> str | None:
        """Why the record `r` cannot join (None: it can)."""
        me, n = r.get("process_id"), r.get("num_processes")
        if self.started:
            return (f"the run of this coordinator started already (process {me}: a process "
                    "launched twice?)")
        if n != self.n:
            return (f"process {me} was given --num-processes {n} and process 0's coordinator "
                    f"{self.n}: every process needs the same")
        if not isinstance(me, int) or not 0 <= me < self.n:
            return f"--process-id {me} is invalid: allowed 0..{self.n - 1}"
        other = self.records.get(me)
        if other is not None:
            return (f"--process-id {me} is given to two processes (PID {other.get('pid')} on "
                    f"{other.get('host')} and PID {r.get('pid')} on {r.get('host')}): each "
                    f"needs its own id 0..{self.n - 1}")
        return None

    def serve_one(self, conn: socket.socket) -> None:
        try:
            line = conn.makefile("rb").readline()
            r = json.loads(line.decode())
            if not isinstance(r, dict):
                raise ValueError(line)
        except (OSError, ValueError):
            conn.close()
            return
        if "bye" in r:  # a process whose client has shut down
            with self.lock:
                self.byes.add(r["bye"])
                if len(self.byes) >= self.n:
                    self.all_gone.set()
            conn.close()
            return
        with self.lock:
            if self.error is not None:
                return _send(conn, {"error": self.error})
            why = self.judge(r)
            if why is not None:
                if self.started:
                    return _send(conn, {"error": why})
                self.conns[-1 - len(self.conns)] = conn
                return self.fail(why)
            self.records[r["process_id"]] = r
            self.conns[r["process_id"]] = conn
            for c in self.conns.values():
                _send(c, {"joined": sorted(self.records)})
            if len(self.records) < self.n:
                waiting = True
            else:
                self.started, waiting = True, False
        if waiting:  # until the others come: a process that leaves first fails them all
            return self.hold(conn, r)
        self.up.wait()
        with self.lock:
            if self.error is None:
                for c in self.conns.values():
                    _send(c, {"records": {str(k): v for k, v in self.records.items()},
                              "port": self.port})

    def hold(self, conn: socket.socket, r: dict) -> None:
        try:
            ended = conn.recv(1) == b""
        except OSError:
            ended = True
        with self.lock:
            if ended and not self.started and self.error is None:
                self.fail(f"process {r['process_id']} (PID {r.get('pid')} on {r.get('host')}) "
                          "left before every process joined (killed, or it gave up waiting: "
                          "its message says why)")

    def serve(self, listener: socket.socket) -> None:
        while True:
            conn, _ = listener.accept()
            threading.Thread(target=self.serve_one, args=(conn,), daemon=True).start()


def rendezvous(host: str, port: int, record: dict, deadline: float) -> tuple[dict, int]:
    """This process's side of the rendezvous: ({process id: record}, the service's port), or
    a one-line ConfigError naming what went wrong, by `deadline` (time.monotonic())."""
    me, address = record["process_id"], join_address(host, port)
    timeout = "within the init timeout (--init-timeout)"
    conn = None
    while conn is None:
        try:
            conn = socket.create_connection((host, port), timeout=1.0)
        except OSError:
            if time.monotonic() >= deadline:
                raise ConfigError(
                    f"process {me}: no coordinator answers at {address} {timeout}: process 0 "
                    "is not running (or it failed: its message says why), or --coordinator "
                    "is not process 0's host and port") from None
            time.sleep(0.2)
    joined = None
    with conn:
        conn.sendall((json.dumps(record) + "\n").encode())
        reader = conn.makefile("rb")
        while True:
            conn.settimeout(max(0.01, deadline - time.monotonic()))
            try:
                line = reader.readline()
            except OSError:  # the deadline
                line = None
            if not line:
                break
            try:
                msg = json.loads(line.decode())
            except ValueError:
                break
            if "error" in msg:
                raise ConfigError(f"process {me}: {msg['error']}")
            if "joined" in msg:
                joined = msg["joined"]
                continue
            return {int(k): v for k, v in msg["records"].items()}, int(msg["port"])
    if joined is None:
        raise ConfigError(f"process {me}: what listens at {address} did not answer as pblrl's "
                          f"coordinator {timeout}: another program's port? (process 0 of this "
                          "run says why it did not start)")
    n = record["num_processes"]
    missing = [j for j in range(n) if j not in joined]
    raise ConfigError(f"process {me}: process{'es' * (len(missing) > 1)} "
                      f"{', '.join(map(str, missing))} of {n} did not join {timeout}: not "
                      "started, or given another --coordinator or --process-id")


def _serve(address: str, num_processes: int, heartbeat_s: int) -> int:
    """The coordinator process: the rendezvous listens first (a bad launch is answered while
    JAX loads), JAX's service starts beside it; the rendezvous sends its port once it runs."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    host, port = split_address(address)
    try:
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        listener = socket.socket(family, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if family == socket.AF_INET6 and host == "::":
            listener.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 0)
        listener.bind((host, port))
        listener.listen(64)
    except OSError as e:  # the port taken between process 0's check and now
        print(f"error {e.strerror or e}", flush=True)
        return 1
    meet = Rendezvous(num_processes, None)
    threading.Thread(target=meet.serve, args=(listener,), daemon=True).start()
    print("ready", flush=True)
    try:
        from jax._src.lib import _jax

        meet.port = _free_port(host)
        meet.service = _jax.get_distributed_runtime_service(  # kept: it runs while referenced
            join_address(host, meet.port), num_processes, heartbeat_timeout=heartbeat_s)
    except Exception as e:
        with meet.lock:
            meet.fail(f"the coordinator could not start JAX's service: "
                      f"{' '.join(str(e).split())[:200]}")
    meet.up.set()
    sys.stdin.readline()  # process 0's "done", or its end
    meet.all_gone.wait(GRACE_S)  # every client shut down, or the others out after a loss
    time.sleep(0.2)
    os._exit(0)


if __name__ == "__main__":
    sys.exit(_serve(sys.argv[1], int(sys.argv[2]), int(sys.argv[3])))
