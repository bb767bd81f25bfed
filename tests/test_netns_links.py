"""The fleet across two network namespaces whose veth link the kernel shapes: tbf (rate) and netem.

The world runs in one namespace, the robots in the other, so every message crosses the veth pair; a
qdisc on the robots' end shapes what they send. A lock-step run must give the in-process result
exactly, whatever the link does to timing. netem is skipped, with the kernel's answer as the
reason, where the kernel has no ``sch_netem``.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from .conftest import COMPARED, FLEET, STARTS, last_json, run_fleet, trajectories
from .netns import netns_available, run_across, two_hosts

pytestmark = [pytest.mark.slow, pytest.mark.e2e,
              pytest.mark.skipif(bool(netns_available()), reason=netns_available() or "ok")]


def veth_of(ns: str) -> str:
    """The name of the veth end that lives in namespace ``ns``."""
    out = subprocess.run(["ip", "-n", ns, "-o", "link", "show", "type", "veth"], capture_output=True, text=True,
                         check=True).stdout
    return out.split(":")[1].strip().split("@")[0]


def qdisc(ns: str, *spec: str) -> subprocess.CompletedProcess:
    """Put ``spec`` (e.g. ``tbf rate 2mbit ...``) as the root qdisc of ``ns``'s veth end."""
    return subprocess.run(["ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", veth_of(ns), "root", *spec],
                          capture_output=True, text=True)


def shaped_bytes(ns: str, kind: str) -> int:
    """Bytes the root qdisc ``kind`` of ``ns``'s veth end has sent (``tc -s``)."""
    out = subprocess.run(["ip", "netns", "exec", ns, "tc", "-s", "qdisc", "show", "dev", veth_of(ns)],
                         capture_output=True, text=True, check=True).stdout
    assert f"qdisc {kind}" in out, out
    return int(out.split("Sent ")[1].split(" bytes")[0])


def clean_run(tmp_path: Path, room_yaml: Path) -> tuple[dict, Path]:
    """The same run in one process: what every shaped run must equal."""
    out = tmp_path / "clean"
    p = run_fleet("explore", "--map", str(room_yaml), "--starts", *STARTS, "--json", "--no-plot", "--quiet",
                  "--out", str(out))
    assert p.returncode == 0, p.stderr
    return last_json(p), out


def test_a_rate_limited_veth_link_gives_the_clean_run(tmp_path: Path, room_yaml: Path) -> None:
    """tbf at 2 mbit/s on the robots' side: slower, the same metrics and trajectories."""
    clean, clean_out = clean_run(tmp_path, room_yaml)
    procs: list[subprocess.Popen] = []
    with two_hosts("tbf", "10.212.0", procs) as (a, b):
        shaped = qdisc(b, "tbf", "rate", "2mbit", "burst", "32kbit", "latency", "400ms")
        assert shaped.returncode == 0, shaped.stderr
        r = run_across(a, b, "10.212.0", room_yaml, tmp_path / "tbf", procs)
        assert shaped_bytes(b, "tbf") > 100_000  # the robots' traffic went through the shaper
    for k in COMPARED:
        assert r[k] == clean[k], k
    assert trajectories(tmp_path / "tbf") == trajectories(clean_out)


def test_netem_delay_and_jitter_on_the_veth_link_give_the_clean_run(tmp_path: Path, room_yaml: Path) -> None:
    """netem (where the kernel has it): 5 ms +- 2 ms each way, the same metrics and trajectories."""
    procs: list[subprocess.Popen] = []
    with two_hosts("nem", "10.213.0", procs) as (a, b):
        shaped = qdisc(b, "netem", "delay", "5ms", "2ms")
        if shaped.returncode != 0:
            pytest.skip(f"no netem in this kernel: 'tc qdisc add ... netem' answered {shaped.stderr.strip()!r}")
        assert qdisc(a, "netem", "delay", "5ms", "2ms").returncode == 0
        r = run_across(a, b, "10.213.0", room_yaml, tmp_path / "netem", procs)
    clean, clean_out = clean_run(tmp_path, room_yaml)
    for k in COMPARED:
        assert r[k] == clean[k], k
    assert trajectories(tmp_path / "netem") == trajectories(clean_out)


def test_a_robot_whose_veth_link_goes_down_past_the_lease_leaves_and_rejoins(tmp_path: Path, room_yaml: Path) -> None:
    """``ip link set down`` on robot 1's link for 6 s (past the 3 s lease) in a real-time run: robot 1 is
    taken out, rejoins as itself when the link comes back, and the run completes; robot 0 (beside the
    world) never notices."""
    import time

    procs: list[subprocess.Popen] = []
    with two_hosts("prt", "10.214.0", procs) as (a, b):
        ep, out = "tcp/10.214.0.1:7447", tmp_path / "part"
        world = subprocess.Popen(["ip", "netns", "exec", a, *FLEET, "world", "--run", "pt", "--listen", ep,
                                  "--map", str(room_yaml), "--robots", "2", "--starts", *STARTS, "--out", str(out),
                                  "--no-plot", "--clock", "realtime"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True)
        procs.append(world)
        for u, ns in ((0, a), (1, b)):
            procs.append(subprocess.Popen(["ip", "netns", "exec", ns, *FLEET, "robot", "--run", "pt", "--connect", ep,
                                           "--robot", str(u), "--speed", "40"], stdout=subprocess.PIPE,
                                          stderr=subprocess.PIPE))
        deadline = time.monotonic() + 120
        while not (out / "world_state.npz").exists() and time.monotonic() < deadline:  # saved: the run is under way
            time.sleep(0.1)
        dev = veth_of(b)
        subprocess.run(["ip", "-n", b, "link", "set", dev, "down"], check=True)
        time.sleep(6.0)
        subprocess.run(["ip", "-n", b, "link", "set", dev, "up"], check=True)
        _, err = world.communicate(timeout=300)
        assert world.returncode == 0, err
        for p in procs[1:]:
            assert p.wait(timeout=60) == 0
    r = json.loads((out / "metrics.json").read_text())
    events = [(e["event"], e["robot"]) for e in r["events"]]
    assert ("died", 1) in events and ("rejoined", 1) in events and ("died", 0) not in events, events
    assert r["reason"] == "coverage" and len({x["pid"] for x in r["robots"]}) == 2
