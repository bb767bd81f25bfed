"""The inbox between Zenoh's callback threads and a process's main loop, and the bare transport benchmark."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from fleet.transport import Inbox, Item

from .conftest import wait_until


def test_inbox_keeps_order_and_counts_what_overflows() -> None:
    inbox = Inbox(capacity=3)
    for i in range(5):
        inbox.push(Item("t", str(i)))
    assert inbox.dropped == 2
    assert [inbox.get(timeout=0).key for _ in range(3)] == ["0", "1", "2"]
    assert inbox.get(timeout=0) is None


def test_inbox_get_waits_for_a_push_from_another_thread() -> None:
    inbox = Inbox()
    threading.Timer(0.05, inbox.push, args=(Item("t", "late"),)).start()
    t0 = time.monotonic()
    assert inbox.get(timeout=5).key == "late"
    assert time.monotonic() - t0 < 4
    t0 = time.monotonic()
    assert inbox.get(timeout=0.05) is None and time.monotonic() - t0 >= 0.04


@pytest.mark.slow
def test_bench_transport_measures_real_round_trips() -> None:
    """scripts/bench_transport.py: a server and client processes echo over Zenoh; round trips are real."""
    script = Path(__file__).resolve().parents[1] / "scripts" / "bench_transport.py"
    p = subprocess.run([sys.executable, str(script), "--clients", "2", "--rate", "20", "--window", "2", "--runs", "1"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    line = p.stdout.strip().splitlines()[-1]
    n = int(line.split(": ")[1].split(" round trips")[0])
    assert 40 <= n <= 2 * 20 * 2  # 2 clients x 20 Hz x 2 s, less the first 10 of each
    p50, p99 = (float(line.split(f"{q} ")[1].split(" ms")[0]) for q in ("p50", "p99"))
    assert 0 < p50 <= p99
    assert p50 < 50  # inside the 50 ms send period: most replies are back before the next ping


def test_a_direct_handler_takes_samples_on_zenohs_thread_and_its_failures_reach_the_inbox() -> None:
    """``subscribe(..., direct=f)``: ``f`` handles samples itself (True), queues them (False), or fails
    (an ``error`` item with the traceback is queued); the session keeps delivering after a failure."""
    from fleet.transport import Node, free_port, make_config

    taken: list[bytes] = []
    ready: list[bytes] = []

    def direct(item: Item) -> bool:
        if item.payload == b"ready":  # the probes that find the subscription in place
            ready.append(item.payload)
            return True
        if item.payload == b"boom":
            raise RuntimeError("handler bug")
        if item.payload == b"queue me":
            return False
        taken.append(item.payload)
        return True

    ep = f"tcp/127.0.0.1:{free_port()}"
    with Node(make_config("peer", listen=[ep])) as rx, Node(make_config("client", connect=[ep])) as tx:
        rx.subscribe("t/direct", "d", direct)
        wait_until(lambda: tx.put_raw("t/direct", b"ready") or ready, 10, "the subscription to reach the client")
        for payload in (b"one", b"boom", b"queue me", b"two"):
            tx.put_raw("t/direct", payload)
        queued = [rx.inbox.get(timeout=5), rx.inbox.get(timeout=5)]
        wait_until(lambda: len(taken) >= 2, 5, "both handled samples")
    assert taken == [b"one", b"two"]
    assert queued[0].tag == "error" and b"RuntimeError: handler bug" in queued[0].payload
    assert (queued[1].tag, queued[1].payload) == ("d", b"queue me")


@pytest.mark.slow
def test_must_arrive_puts_survive_a_flood_forwarded_by_the_same_peer() -> None:
    """The fleet's shape: a flooder sends 64 MB messages through a router to a peer (the world),
    which forwards them to its client (a robot) while putting its own ticks to it. Ticks put with
    ``must_arrive`` all arrive (with Zenoh's default drop policy some are lost, as in a flaky
    fuzz test whose lock-step run then waited 30 s for an action that was never asked for)."""
    from fleet.transport import Node, free_port, make_config

    router_ep, peer_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    got: list[int] = []
    floods: list[int] = []  # messages the flooder has put
    with (Node(make_config("router", listen=[router_ep])),
          Node(make_config("peer", listen=[peer_ep], connect=[router_ep])) as world,
          Node(make_config("client", connect=[peer_ep])) as robot,
          Node(make_config("client", connect=[router_ep])) as flooder):
        robot.subscribe("t/robot/tick", "tick", direct=lambda item: got.append(int(item.payload)) or True)
        robot.subscribe("t/robot/flood", "flood", direct=lambda item: True)  # so the world forwards the flood
        deadline = time.monotonic() + 10
        while not got and time.monotonic() < deadline:  # until the subscription has reached the world
            world.put_raw("t/robot/tick", b"-1", must_arrive=True)
            time.sleep(0.05)
        stop = threading.Event()
        big = b"\0" * (64 * 1024 * 1024 + 1)

        def flood() -> None:
            while not stop.is_set():
                flooder.put_raw("t/robot/flood", big)
                floods.append(1)
                time.sleep(0.01)  # as fast as a flooder can: the pause only lets other threads run

        flooding = threading.Thread(target=flood)
        flooding.start()
        try:
            wait_until(lambda: len(floods) >= 2, 10, "the flood to be under way")  # the ticks go out during it
            for i in range(1000):
                world.put_raw("t/robot/tick", str(i).encode(), must_arrive=True)
                time.sleep(0.001)  # a tick rate, spreading the ticks over the flood
        finally:
            stop.set()
            flooding.join()
        deadline = time.monotonic() + 10
        while (not got or got[-1] != 999) and time.monotonic() < deadline:
            time.sleep(0.05)
    assert [i for i in got if i >= 0] == list(range(1000))


def test_an_in_order_put_arrives_after_every_ordinary_put_before_it() -> None:
    """The world's last view (``must_arrive, in_order``) follows a stream of ordinary views: it must arrive
    last, or a watcher takes an older view for the last one and misses the end of the run (a flaky
    Foxglove test whose bridge waited for the end until it was killed)."""
    from fleet.transport import Node, free_port, make_config

    ep = f"tcp/127.0.0.1:{free_port()}"
    got: list[bytes] = []
    with (Node(make_config("peer", listen=[ep])) as world,
          Node(make_config("client", connect=[ep])) as watcher):
        watcher.subscribe("t/view", "view", direct=lambda item: got.append(bytes(item.payload[:4])) or True)
        wait_until(lambda: world.matched("t/view"), 10, "the watcher's subscription to reach the world")
        view = b"\0" * 200_000
        for round_ in range(20):
            for _ in range(20):
                world.put_raw("t/view", b"data" + view)
            world.put_raw("t/view", b"last", must_arrive=True, in_order=True)
            wait_until(lambda: got and got[-1] == b"last", 10, "the last view")  # noqa: B023
            time.sleep(0.05)  # anything still on its way would arrive now
            assert got[-1] == b"last", f"round {round_}: an ordinary view arrived after the last one"
            got.clear()
        assert world._publisher("t/view", True, True).priority == world._publisher("t/view", False).priority


_THREADS_SCRIPT = """
import collections, json, os, time
from fleet.transport import Node, free_port, make_config
ep = f"tcp/127.0.0.1:{free_port()}"
with Node(make_config("router", listen=[ep])) as router, Node(make_config("client", connect=[ep])) as client:
    got, probes = [], []
    client.subscribe("t/x", "x", lambda item: (probes if item.payload == b"probe" else got).append(item) or True)
    deadline = time.monotonic() + 10
    while not probes and time.monotonic() < deadline:  # until the subscription has reached the router
        router.put_raw("t/x", b"probe")
        time.sleep(0.05)
    for i in range(200):
        router.put_raw("t/x", b"%d" % i)
        time.sleep(0.001)
    deadline = time.monotonic() + 10
    while len(got) < 200 and time.monotonic() < deadline:
        time.sleep(0.01)
    names = collections.Counter(open(f"/proc/self/task/{t}/comm").read().strip().rsplit("-", 1)[0]
                                for t in os.listdir("/proc/self/task"))
    print(json.dumps({"got": len(got), "threads": names, "runtime": os.environ.get("ZENOH_RUNTIME")}))
"""


def _zenoh_threads(runtime: str | None) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    if runtime is not None:
        env["ZENOH_RUNTIME"] = runtime
    p = subprocess.run([sys.executable, "-c", _THREADS_SCRIPT], capture_output=True, text=True, env=env, timeout=60)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_sessions_run_zenohs_receive_runtime_on_one_thread_unless_the_environment_says_otherwise() -> None:
    """Node sets ZENOH_RUNTIME (one worker per runtime) before the first session opens; a user's value wins."""
    from fleet.transport import LEAN_RUNTIME

    lean = _zenoh_threads(None)
    assert lean["got"] == 200 and lean["runtime"] == LEAN_RUNTIME
    assert lean["threads"]["rx"] == 1  # Zenoh's own default starts two receiving threads here
    own = _zenoh_threads("(rx:(worker_threads:2))")
    assert own["got"] == 200 and own["runtime"] == "(rx:(worker_threads:2))"
    assert own["threads"]["rx"] == 2


def test_zenoh_options_are_declared_once_and_build_the_config() -> None:
    import argparse
    import json

    from fleet.options import add_endpoints_argument, add_zenoh_arguments
    from fleet.transport import config_from_args

    p = argparse.ArgumentParser()
    add_zenoh_arguments(p)
    a = p.parse_args(["--listen=tcp/127.0.0.1:7001", "--connect", "tcp/127.0.0.1:7002", "--connect=tcp/127.0.0.1:7003"])
    conf = config_from_args(a, "peer")
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7001"]
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7002", "tcp/127.0.0.1:7003"]
    assert p.parse_args([]).connect == [] and p.parse_args([]).listen == []

    only = argparse.ArgumentParser()  # a process with --connect alone (no --listen attribute at all)
    add_endpoints_argument(only, "--connect", "the arena's", required=True)
    conf = config_from_args(only.parse_args(["--connect=tcp/127.0.0.1:7004"]), "client", connect_timeout_s=2.0)
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7004"]
    assert json.loads(conf.get_json("connect/timeout_ms")) == 2000
