"""The pieces of a multi-process launch that need no second process: the coordinator's address
and bind rules, the rendezvous (its refusals and its answer, over real sockets in threads), the
launch records' comparison, the command's identity, the native-output filter, the padding
helpers and the merge's width line."""

import json
import os
import socket
import threading
import time

import numpy as np
import pytest

from pblrl_jax.runs import coordinator, devices, launch, native_output, peers
from pblrl_jax.runs.errors import ConfigError

pytestmark = pytest.mark.unit


def test_addresses_and_where_the_coordinator_listens(monkeypatch):
    assert coordinator.split_address("127.0.0.1:12345") == ("127.0.0.1", 12345)
    assert coordinator.split_address("[::1]:80") == ("::1", 80)
    for bad in ("127.0.0.1", "host:0", "host:70000", ":12", "host:x"):
        with pytest.raises(ConfigError, match="allowed HOST:PORT"):
            coordinator.split_address(bad)
    for name in (coordinator.BIND_ENV, "JAX_COORDINATOR_BIND_ADDRESS"):
        monkeypatch.delenv(name, raising=False)
    assert coordinator.bind_host("127.0.0.1", None, detected=False) == "127.0.0.1"
    assert coordinator.bind_host("node001", None, detected=True) == "::"  # a cluster's address
    assert coordinator.bind_host("127.0.0.1", "0.0.0.0", detected=False) == "0.0.0.0"
    assert coordinator.bind_host("127.0.0.1", "[::]:5", detected=False) == "::"
    monkeypatch.setenv(coordinator.BIND_ENV, "0.0.0.0")
    assert coordinator.bind_host("127.0.0.1", None, detected=False) == "0.0.0.0"


def test_a_port_in_use_is_one_line():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        with pytest.raises(ConfigError, match=rf"cannot listen on 127\.0\.0\.1:{port} .*in use"):
            coordinator.check_bindable("127.0.0.1", port)
    assert coordinator.check_bindable("127.0.0.1", port) == "127.0.0.1"  # free again


def _meet(n: int, records: list) -> list:
    """The rendezvous of `records` (launch records) at a Rendezvous of `n` processes on a free
    loopback port: [(records, port) or the ConfigError's text], one per record."""
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(8)
    port = listener.getsockname()[1]
    meet = coordinator.Rendezvous(n, 4242)
    meet.up.set()
    threading.Thread(target=meet.serve, args=(listener,), daemon=True).start()
    out = [None] * len(records)

    def one(i):
        try:
            out[i] = coordinator.rendezvous("127.0.0.1", port, records[i], time.monotonic() + 5)
        except ConfigError as e:
            out[i] = str(e)

    threads = [threading.Thread(target=one, args=(i,)) for i in range(len(records))]
    for t in threads:
        t.start()
        time.sleep(0.05)
    for t in threads:
        t.join(10)
    listener.close()
    return out


def _record(i, n, **identity):
    return {"process_id": i, "num_processes": n, "pid": 1000 + i, "host": "h", "host_id": "h",
            "jax": "x", "identity": {"--out": "/runs/d", **identity}}


def test_the_rendezvous_answers_every_process_or_refuses_all():
    ok = _meet(2, [_record(0, 2), _record(1, 2)])
    assert [port for _, port in ok] == [4242, 4242] and sorted(ok[0][0]) == [0, 1]
    counts = _meet(3, [_record(0, 3), _record(1, 2)])
    assert all("process 1 was given --num-processes 2 and process 0's coordinator 3" in x
               for x in counts), counts
    twice = _meet(3, [_record(0, 3), _record(1, 3), dict(_record(1, 3), pid=7)])
    assert all("--process-id 1 is given to two processes" in x for x in twice), twice
    missing = _meet(3, [_record(0, 3), _record(1, 3)])  # the first to give up tells the other
    assert "process 2 of 3 did not join within the init timeout" in missing[0], missing
    assert "process 0 (PID 1000 on h) left before every process joined" in missing[1], missing


def test_nothing_listening_or_another_program_is_one_line():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(ConfigError, match="no coordinator answers at 127.0.0.1"):
        coordinator.rendezvous("127.0.0.1", port, _record(1, 2), time.monotonic() + 0.5)
    with socket.socket() as s:  # something that accepts and never answers
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        with pytest.raises(ConfigError, match="did not answer as pblrl's coordinator"):
            coordinator.rendezvous("127.0.0.1", s.getsockname()[1], _record(1, 2),
                                   time.monotonic() + 0.5)


def test_launch_records_that_differ_name_the_flag(tmp_path):
    a, b = _record(0, 2), _record(1, 2, **{"--out": "/runs/e"})
    with pytest.raises(ConfigError, match=r"process 1 was started differently: --out "
                                          r"'/runs/e' there, '/runs/d' here"):
        peers.check_records(a, {0: a, 1: b})
    peers.check_records(a, {0: a, 1: _record(1, 2)})
    cfg = tmp_path / "c.yaml"
    cfg.write_text("seeds: 2\n")
    args = {"command": "run", "config": str(cfg), "out": "runs/x", "process_id": 1,
            "quiet": True, "coordinator": "h:1", "seeds": None, "main": print}
    ident = launch.identity_of(args)
    assert ident["--out"] == os.path.abspath("runs/x") and "--process-id" not in ident
    assert "--quiet" not in ident and "--coordinator" not in ident and "--main" not in ident
    digest = ident[f"the contents of {cfg}"]
    cfg.write_text("seeds: 3\n")  # the same path, other contents (another host's copy)
    assert launch.identity_of(args)[f"the contents of {cfg}"] != digest


def test_native_noise_is_told_from_pblrl_lines():
    noise = [b"[Gloo] Rank 0 is connected to 2 peer ranks. Expected number of connected peer "
             b"ranks is : 2",
             b"E1222 11:11:09.662213   29698 coordination_service_agent.cc:289] Polled an error",
             b"I0000 00:00:1766401869.123456   42 grpc.cc:12] hello"]
    kept = [b"pblrl: error: process 1: process 0 of 3 is lost",
            b"F1222 11:49:46.286820   26240 client.h:80] Terminating process",
            b"    @     0x7f560e5e0634  absl::log_internal::LogMessage::SendToLog()"]
    assert all(native_output.NOISE.match(x) for x in noise)  # dropped under --quiet
    assert not any(native_output.NOISE.match(x) for x in kept)
    chatter = [x for x in noise if native_output.CHATTER.match(x)]  # dropped always
    assert chatter == [noise[0], noise[2]]


def test_padding_lanes_repeat_the_last_seed_and_are_cut():
    x = {"a": np.arange(7 * 2).reshape(7, 2), "b": np.arange(7)}
    p = devices.pad_rows(x, 9)
    assert p["a"].shape == (9, 2) and (p["a"][7:] == x["a"][6]).all() and list(p["b"][6:]) == [6] * 3
    assert all(np.array_equal(devices.cut_rows(p, 7)[k], x[k]) for k in x)
    assert devices.padded_rows(7) == 7  # one process: no padding
    from pblrl_jax.runs.start import saved_rows

    assert saved_rows({"structure": {"shapes": [[9, 2], [9]]}}, 7) == 9
    assert saved_rows({"structure": {"shapes": [[7, 2]]}}, 7) == 7


def test_the_merge_line_says_the_width():
    from pblrl_jax.commands.merge import width_note

    note = width_note(2, 4, 2)
    assert note.startswith("2 seeds per seed group: equal bit for bit to the run of these 4 "
                           "seeds with --seed-groups 2")
    assert "--seed-groups 1 included) up to float rounding" in note


class _Stopped(Exception):
    pass


def test_the_watch_names_the_lost_or_late_peer(monkeypatch):
    """`peers.Watch._judge` on made-up heartbeats (no thread, no service): an ended or silent
    peer is lost, a failed one says so, a live peer behind a collective past --peer-timeout
    is late unless it is compiling or in a collective itself."""
    def stop(line, lost, late=False):
        raise _Stopped(line, lost, late)

    monkeypatch.setattr(peers, "stop", stop)
    records = {j: {"pid": 10 ** 7 + j, "host_id": "elsewhere"} for j in range(3)}
    w = peers.Watch(None, 0, 3, peer_timeout=30, records=records)
    now = time.monotonic()

    def beats(b=None):
        return {f"{peers.PREFIX}beat/{j}": json.dumps(dict(
            {"n": 1, "seq": 5, "state": "run"}, **(b or {}).get(j, {}))) for j in (1, 2)}

    w._update(beats(), now)
    w._judge(now)  # all well
    w._update(beats({2: {"state": "abort", "lost": None}}), now)
    with pytest.raises(_Stopped, match="process 2 failed"):
        w._judge(now)
    w._update(beats(), now)
    with pytest.raises(_Stopped, match="process 1 of 3 is lost: it sent no heartbeat"):
        w._judge(now + peers.DEAD_AFTER_S + 1)
    w.waits = [(6, "the gather", now - 40, True)]  # this process waits at collective 6
    w._update(beats({1: {"n": 2, "seq": 6}, 2: {"n": 2, "busy": "compiling"}}), now)
    w._judge(now)  # process 2 is behind but compiling: excused
    w._update(beats({1: {"n": 3, "seq": 6}, 2: {"n": 3}}), now + 31)
    with pytest.raises(_Stopped, match="process 2 has not reached the gather within 30 s") as e:
        w._judge(now + 31.5)
    assert e.value.args[1:] == (2, True)
    w.seen[2]["excused"] = now + 31
    w._update(beats({1: {"n": 4, "seq": 6}, 2: {"n": 4, "seq": 6}}), now + 40)
    w._judge(now + 40)  # every process reached it: its own clock starts
    w._update(beats({1: {"n": 5, "seq": 6}, 2: {"n": 5, "seq": 6}}), now + 70)
    w._judge(now + 70)
    with pytest.raises(_Stopped, match=r"has not completed within 30 s \(--peer-timeout\) although every"):
        w._judge(now + 71)
