"""Benchmark: the bare Zenoh round trip of a fleet's shape, with no world and no robot work.

One server process and N client processes, set up exactly as ``fleet up`` sets up
the world and the robots (:mod:`fleet.transport`: the server a listening peer, the
clients connected to it directly, every message through a Zenoh callback into an
:class:`~fleet.transport.Inbox` and out of it on the main thread). Each client sends
``--bytes`` bytes at ``--rate`` messages per second (spread phases, as real-time
robots are) and the server echoes them at once. The round trip is measured where a
robot measures its sensing round trip: message sent -> reply taken by the main loop.

This is the floor the fleet's sensing round trip stands on: whatever the machine
adds to a message's wake-ups on its way through two processes and back.

    python scripts/bench_transport.py [--clients 8] [--rate 10] [--window 15] [--runs 3]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import numpy as np

from fleet.transport import Node, free_port, make_config

RUN = "bench-transport"


def serve(endpoint: str, window_s: float) -> None:
    """Echo every client's message back on its reply key until the window ends."""
    with Node(make_config("peer", listen=[endpoint])) as node:
        node.subscribe(f"{RUN}/client/*/ping", "ping")
        node.token(f"{RUN}/alive/server")
        end = time.monotonic() + window_s + 30.0
        while time.monotonic() < end:
            item = node.inbox.get(timeout=0.1)
            if item is not None:
                node.put_raw(item.key.rsplit("/", 1)[0] + "/pong", item.payload)


def client(endpoint: str, cid: int, rate: float, size: int, window_s: float) -> None:
    """Send at ``rate`` Hz, measure each reply's round trip, print them as JSON."""
    with Node(make_config("client", connect=[endpoint])) as node:
        node.subscribe(f"{RUN}/client/{cid}/pong", "pong")
        node.watch_liveliness(f"{RUN}/alive/server", "server")
        while (item := node.inbox.get(timeout=30)) is not None and not item.alive:
            pass
        payload = bytes(size)
        period = 1.0 / rate
        next_send = time.monotonic() + (cid * 0.6180339887) % 1.0 * period
        end = next_send + window_s
        rtts: list[float] = []
        while time.monotonic() < end:
            time.sleep(max(0.0, next_send - time.monotonic()))
            next_send = max(next_send + period, time.monotonic())
            sent = time.perf_counter()
            node.put_raw(f"{RUN}/client/{cid}/ping", payload)
            while (item := node.inbox.get(timeout=1.0)) is not None and item.tag != "pong":
                pass
            if item is not None:
                rtts.append(time.perf_counter() - sent)
        print(json.dumps({"rtt_ms": [round(v * 1e3, 4) for v in rtts[10:]]}), flush=True)


def floor_rtts(clients: int = 8, rate: float = 10.0, size: int = 400, window_s: float = 15.0) -> np.ndarray:
    """Every client's round trips (ms) of one run: a server and ``clients`` client processes."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    me = [sys.executable, __file__]
    server = subprocess.Popen([*me, "--serve", ep, "--window", str(window_s)])
    procs = [subprocess.Popen([*me, "--client", ep, "--id", str(c), "--rate", str(rate), "--bytes", str(size),
                               "--window", str(window_s)], stdout=subprocess.PIPE, text=True)
             for c in range(clients)]
    try:
        out = [json.loads(p.communicate(timeout=window_s + 120)[0].strip().splitlines()[-1])["rtt_ms"] for p in procs]
    finally:
        server.kill()
        server.wait()
    return np.concatenate([np.asarray(v, dtype=float) for v in out])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clients", type=int, default=8)
    p.add_argument("--rate", type=float, default=10.0, help="messages per second per client")
    p.add_argument("--bytes", type=int, default=400, help="message size (a robot's action is a few hundred bytes)")
    p.add_argument("--window", type=float, default=15.0, help="seconds each client sends")
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--serve", metavar="ENDPOINT", help=argparse.SUPPRESS)
    p.add_argument("--client", metavar="ENDPOINT", help=argparse.SUPPRESS)
    p.add_argument("--id", type=int, default=0, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.serve:
        serve(a.serve, a.window)
        return
    if a.client:
        client(a.client, a.id, a.rate, a.bytes, a.window)
        return
    runs = [floor_rtts(a.clients, a.rate, a.bytes, a.window) for _ in range(a.runs)]
    pooled = np.concatenate(runs)
    print(f"bare Zenoh round trip, {a.clients} clients x {a.rate:g} Hz x {a.bytes} bytes, {a.runs} runs of "
          f"{a.window:g} s: {pooled.size} round trips, p50 {np.percentile(pooled, 50):.2f} ms, "
          f"p99 {np.percentile(pooled, 99):.2f} ms, over 5 ms {100 * (pooled > 5).mean():.2f}%; p99 per run "
          f"{', '.join(f'{np.percentile(r, 99):.2f}' for r in runs)} ms")


if __name__ == "__main__":
    main()
