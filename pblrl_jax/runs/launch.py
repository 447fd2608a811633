"""Joining a multi-process run (`pblrl run/resume/sweep --distributed`, or
`devices.initialize_distributed` from Python), every step bounded and each failure one line:

1. the coordinator address, process count and id from the flags, JAX_COORDINATOR_ADDRESS /
   JAX_NUM_PROCESSES / JAX_PROCESS_ID, or the cluster (SLURM, Open MPI: JAX's detection);
2. process 0 checks that it can listen where the coordinator should (the host given, so
   loopback stays loopback; `--coordinator-bind` or $PBLRL_COORDINATOR_BIND for another, e.g.
   `0.0.0.0` on a cluster) and starts the coordinator in a process of its own
   (`coordinator.start`: pblrl's rendezvous at HOST:PORT, JAX's service on a free port);
3. every process meets the others at the rendezvous (`coordinator.rendezvous`: the process
   count, ids, and, once all are there, every launch record compared by `peers.check_records`:
   the command's identity, the jax version), all within `init_timeout` seconds;
4. only then JAX's distributed client connects (bounded too) and is installed as
   `jax.distributed`'s, with heartbeat timeouts far beyond pblrl's own, so that JAX never
   aborts a process first; every process watches the others (`peers.start`) and at exit ends
   with them (`peers.leave`).
A launch that fails prints one line and exits 2 before anything is written. Native libraries'
output is kept off stdout (`native_output`).
"""

from __future__ import annotations

import atexit
import os
import threading
import time
from typing import Optional

from pblrl_jax.runs import coordinator, native_output, peers
from pblrl_jax.runs.errors import ConfigError

INIT_TIMEOUT_S = 60.0
PEER_TIMEOUT_S = 30.0
# Identity keys that may differ between the processes of one run.
PER_PROCESS = {"process_id", "quiet", "no_plot", "cache_dir", "debug", "coordinator",
               "coordinator_bind", "init_timeout", "peer_timeout", "main", "num_processes",
               "distributed"}
_state = {"service": None, "kept": [], "rendezvous": None}


def identity_of(args: dict) -> dict:
    """The command's identity from its parsed flags (`vars(args)`): every flag but those that
    may differ per process, the paths made absolute, and a digest of the files they name (an
    experiment file, a run directory's config.yaml), so another file of the same name on one
    host is caught too."""
    out = {}
    for key, v in sorted(args.items()):
        if key in PER_PROCESS or callable(v):
            continue
        name = key.upper() if key in ("config", "dir", "command") else "--" + key.replace("_", "-")
        if key in ("config", "out", "dir") and isinstance(v, str):
            v = os.path.abspath(v)
            target = os.path.join(v, "config.yaml") if key == "dir" else v
            if key != "out":
                out[f"the contents of {target}"] = peers.file_digest(target)
        out[name] = v
    return out


def _env_int(name: str) -> Optional[int]:
    v = os.environ.get(name)
    if v is None:
        return None
    if not v.strip().lstrip("-").isdigit():
        raise ConfigError(f"${name}={v!r} is invalid: allowed an integer")
    return int(v)


def resolve(address, num_processes, process_id, timeout_s: float):
    """(address, P, I, local device ids, detected): from the arguments, the environment or
    the cluster; one-line ConfigErrors for what is missing or out of range."""
    address = address or os.environ.get("JAX_COORDINATOR_ADDRESS")
    n = num_processes if num_processes is not None else _env_int("JAX_NUM_PROCESSES")
    me = process_id if process_id is not None else _env_int("JAX_PROCESS_ID")
    local, detected = None, False
    if None in (address, n, me):
        from jax._src import clusters

        found = clusters.ClusterEnv.auto_detect_unset_distributed_params(
            address, n, me, None, None, int(timeout_s))
        detected = address is None and found[0] is not None
        address, n, me, local = found
    if address is None:
        raise ConfigError("--distributed: no coordinator address: give --coordinator HOST:PORT "
                          "(process 0's host and a free port), or run under SLURM or Open MPI")
    for name, v in (("--num-processes", n), ("--process-id", me)):
        if v is None:
            raise ConfigError(f"--distributed: {name} is not given and no cluster gives it")
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"--num-processes {n!r} is invalid: allowed an integer >= 1")
    if isinstance(me, bool) or not isinstance(me, int) or not 0 <= me < n:
        raise ConfigError(f"--process-id {me!r} is invalid: allowed 0..{n - 1} "
                          f"(--num-processes {n})")
    return address, n, me, local, detected


def _connect(address: str, me: int, n: int, deadline: float, heartbeat_s: int, local,
             records: dict):
    """JAX's distributed client, connected (every process joined) and installed as
    `jax.distributed`'s. JAX's own join timeout is never reached (its failure aborts the
    process): the connect runs in a thread, and past `deadline` this process prints one line
    and exits 2."""
    import jax
    from jax._src import distributed as jd
    from jax._src.lib import _jax

    st = jd.global_state
    if st.client is not None:
        raise ConfigError("--distributed: this process has joined a distributed run already")
    if local:
        ids = ",".join(str(x) for x in local)
        jax.config.update("jax_cuda_visible_devices", ids)
        jax.config.update("jax_rocm_visible_devices", ids)
    client = _jax.get_distributed_runtime_client(
        address, me, init_timeout=24 * 3600, heartbeat_timeout=heartbeat_s, shutdown_timeout=30,
        use_compression=True, shutdown_on_destruction=False)
    _state["kept"].append(client)  # never destroyed before the exit
    t = threading.Thread(target=client.connect, name="pblrl-connect", daemon=True)
    t.start()
    local_peers = {j: int(r["pid"]) for j, r in records.items()
                   if j != me and r.get("host_id") == peers.host_id()}
    while t.is_alive() and time.monotonic() < deadline:
        t.join(0.2)
        gone = [j for j, pid in local_peers.items() if peers.process_ended(pid)]
        if gone and t.is_alive():
            fail_launch(f"process {me}: process {gone[0]} ended before it joined JAX's "
                        "coordination service (killed? its message says why)")
    if t.is_alive():
        fail_launch(f"process {me}: JAX's coordination service at {address} did not see all "
                    f"{n} processes join within the init timeout (--init-timeout): one of them "
                    "died after the rendezvous?")
    st.coordinator_address, st.process_id, st.num_processes = address, me, n
    st.client = client
    return client


def fail_launch(line: str) -> None:
    """One line and exit 2 at once (nothing written yet; a blocked JAX call is not waited)."""
    import sys

    try:
        sys.stderr.flush()
        os.write(sys.stderr.fileno(), f"pblrl: error: {line}\n".encode())
    finally:
        os._exit(2)


def join(coordinator_address=None, num_processes=None, process_id=None, *, bind=None,
         init_timeout: float = INIT_TIMEOUT_S, peer_timeout: float = PEER_TIMEOUT_S,
         quiet: bool = False, identity: Optional[dict] = None) -> None:
    """Joins a multi-process run (the module docstring's steps)."""
    import jax

    for name, v in (("--init-timeout", init_timeout), ("--peer-timeout", peer_timeout)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
            raise ConfigError(f"{name} {v!r} is invalid: allowed a number of seconds > 0")
    address, n, me, local, detected = resolve(coordinator_address, num_processes, process_id,
                                              init_timeout)
    host, port = coordinator.split_address(address)
    peers.configure(quiet)
    native_output.install(quiet)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU devices only
    heartbeat = int(max(100, 4 * peer_timeout))
    deadline = time.monotonic() + init_timeout
    if me == 0:
        ip = coordinator.check_bindable(coordinator.bind_host(host, bind, detected), port)
        _state["service"] = coordinator.start(ip, port, n, heartbeat, init_timeout)
    mine = peers.record(n, me, identity or {})
    records, service_port = coordinator.rendezvous(host, port, mine, deadline)
    _state["rendezvous"] = (host, port)
    peers.check_records(mine, records)
    client = _connect(coordinator.join_address(host, service_port), me, n,
                      time.monotonic() + init_timeout, heartbeat, local, records)
    atexit.register(_at_exit)
    peers.start(client, me, n, peer_timeout, records)


def _shutdown() -> None:
    """JAX's client shut down with the others' (every process has left), then the service."""
    from jax._src import distributed as jd

    st = jd.global_state
    try:
        if st.client is not None:
            st.client.shutdown()
    except Exception:
        pass
    st.client = None
    coordinator.bye(*_state["rendezvous"], st.process_id)
    if _state["service"] is not None:
        coordinator.finish(_state["service"])


def _at_exit() -> None:
    from jax._src import distributed as jd

    if peers.active() is not None:
        peers.leave(_shutdown)
    st = jd.global_state
    if st.client is not None:  # not shut down with the others: nothing for JAX to wait for
        _state["kept"].append(st.client)
        st.client = None
