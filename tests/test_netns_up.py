"""``fleet up --link-via netns``: each robot in a network namespace of its own, its veth pair shaped by ``tc``.

The namespaces, veths and qdiscs are the launcher's own (:mod:`fleet.netns`); these tests check that a
shaped lock-step run equals the in-process one, that a partition (the robot's veth set down) takes the
robot out and lets it rejoin, that a spec needing ``netem`` fails up front with the kernel's answer where
the kernel has none, and that nothing of a run (namespace, veth, process) is left afterwards, however it
ended. Skipped with the reason where namespaces cannot be made (not root, or not permitted).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from fleet import netns
from fleet.link import LinkSpec

from .conftest import COMPARED, FLEET, STARTS, last_json, run_fleet, trajectories
from .netns import netns_available

needs_netns = pytest.mark.skipif(bool(netns_available()), reason=netns_available() or "ok")


def up(tmp: Path, room_yaml: Path, name: str, *args: str) -> subprocess.CompletedProcess:
    """``fleet up --link-via netns ARGS`` on the room map with the paper's starts, waited for."""
    return run_fleet("up", "--map", str(room_yaml), "--starts", *STARTS, "--json", "--no-plot", "--quiet",
                     "--link-via", "netns", "--out", str(tmp / name), *args, timeout=400)


def assert_nothing_left(r: dict) -> None:
    """No process, namespace or veth of run ``r`` remains."""
    for proc in r["processes"]:
        with pytest.raises(ProcessLookupError):
            os.kill(proc["pid"], 0)
    names = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    devs = subprocess.run(["ip", "-o", "link", "show"], capture_output=True, text=True).stdout
    links = r["link"]["links"]
    assert links, r["link"]
    for link in links.values():
        assert link["namespace"] not in names.split()
        assert f" {link['host_dev']}@" not in devs and f" {link['host_dev']}:" not in devs


# ----------------------------------------------------------------------------- quick: words and refusals

def test_qdisc_words_for_each_kind_of_spec() -> None:
    assert netns.qdisc(None) == [] and netns.qdisc(LinkSpec()) == []
    assert netns.qdisc(LinkSpec.parse("rate 2mbit")) == ["tbf", "rate", "2000000bit", "burst", "4096",
                                                         "latency", netns.TBF_LATENCY]
    assert netns.qdisc(LinkSpec.parse("delay 50ms jitter 10ms loss 5% rate 1mbit")) == [
        "netem", "delay", "50000us", "10000us", "loss", "5%", "rate", "1000000bit"]
    assert not netns.needs_netem(LinkSpec.parse("rate 1mbit")) and netns.needs_netem(LinkSpec.parse("loss 1%"))


def test_netns_without_root_is_refused_clearly(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    with pytest.raises(netns.NetnsError, match="needs root.*--link-via relay"):
        netns.check(LinkSpec.parse("rate 1mbit"))


def test_a_cut_partition_is_refused_with_netns(tmp_path: Path, room_yaml: Path) -> None:
    p = run_fleet("up", "--map", str(room_yaml), "--link-via", "netns", "--partition", "1@1:1:cut",
                  "--out", str(tmp_path), timeout=60)
    assert p.returncode == 2 and "leave out ':cut'" in p.stderr, p.stderr
    assert not (tmp_path / "logs").exists()


@needs_netns
def test_a_plane_that_fails_half_way_removes_what_it_made() -> None:
    """netem asked of a kernel without it fails at the first qdisc, after a namespace and veth were made: both
    go (where the kernel has netem the plane is built, then removed)."""
    plane = netns.Plane(2, LinkSpec.parse("delay 5ms"))
    try:
        plane.build()
    except netns.NetnsError as exc:
        assert "qdisc" in str(exc)
    finally:
        plane.remove()
    assert netns.leftovers(os.getpid()) == []


# ----------------------------------------------------------------------------- fleets in namespaces

@needs_netns
@pytest.mark.slow
@pytest.mark.e2e
def test_lockstep_through_tbf_shaped_namespaces_equals_the_in_process_run(tmp_path: Path, room_yaml: Path) -> None:
    """tbf at 2 mbit/s on both ends of every robot's veth pair: the same metrics and trajectories."""
    ex = run_fleet("explore", "--map", str(room_yaml), "--starts", *STARTS, "--json", "--no-plot", "--quiet",
                   "--out", str(tmp_path / "explore"))
    assert ex.returncode == 0, ex.stderr
    p = up(tmp_path, room_yaml, "tbf", "--link", "rate 2mbit")
    assert p.returncode == 0, p.stderr[-3000:]
    clean, r = last_json(ex), last_json(p)
    for k in COMPARED:
        assert r[k] == clean[k], k
    assert trajectories(tmp_path / "tbf") == trajectories(tmp_path / "explore")
    link = r["link"]
    assert link["mechanism"] == netns.MECHANISM and link["transport"] == "tcp" and link["qdisc"].startswith("tbf")
    assert set(link["links"]) == {"0", "1"}
    for one in link["links"].values():  # every robot's traffic crossed its shaper, both ways
        assert one["bytes_up"] > 50_000 and one["bytes_down"] > 50_000, one
    saved = json.loads((tmp_path / "tbf" / "metrics.json").read_text())
    assert saved["link"]["mechanism"] == netns.MECHANISM
    assert all(x["exit_code"] == 0 for x in r["processes"]) and len(r["processes"]) == 3  # no relays
    assert_nothing_left(r)


@needs_netns
@pytest.mark.slow
@pytest.mark.e2e
def test_a_partition_sets_the_robots_veth_down_and_it_rejoins(tmp_path: Path, room_yaml: Path) -> None:
    """Real time, robot 1's veth down 2 s in for 6 s (past the 3 s lease): it dies, rejoins, the run completes."""
    p = up(tmp_path, room_yaml, "part", "--clock", "realtime", "--speeds", "40", "--partition", "1@2:6")
    assert p.returncode == 0, p.stderr[-3000:]
    r = last_json(p)
    events = [(e["event"], e["robot"]) for e in r["events"]]
    assert ("died", 1) in events and ("rejoined", 1) in events and ("died", 0) not in events, events
    assert events.index(("died", 1)) < events.index(("rejoined", 1))
    assert r["reason"] == "coverage" and sorted(x["robot"] for x in r["robots"]) == [0, 1]
    (part,) = r["partitions"]
    assert part["mode"] == "link down" and part["began_s"] >= 2 and part["healed_s"] >= 8
    assert r["link"]["mechanism"] == netns.MECHANISM and r["link"]["qdisc"] is None
    assert_nothing_left(r)


@needs_netns
@pytest.mark.slow
@pytest.mark.e2e
def test_a_netem_spec_fails_up_front_with_the_kernels_answer_or_runs(tmp_path: Path, room_yaml: Path) -> None:
    """Where the kernel has no sch_netem, delay fails before anything starts, quoting tc and naming the relay;
    where it has netem, the lock-step run gives the in-process result."""
    before = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    p = up(tmp_path, room_yaml, "netem", "--link", "delay 5ms jitter 2ms")
    if p.returncode == 0:
        r = last_json(p)
        ex = run_fleet("explore", "--map", str(room_yaml), "--starts", *STARTS, "--json", "--no-plot", "--quiet",
                       "--out", str(tmp_path / "explore"))
        for k in COMPARED:
            assert r[k] == last_json(ex)[k], k
        assert r["link"]["qdisc"].startswith("netem")
        assert_nothing_left(r)
        return
    assert p.returncode == 2, p.stderr
    assert "netem" in p.stderr and "answered" in p.stderr and "--link-via relay" in p.stderr, p.stderr
    assert not (tmp_path / "netem" / "logs").exists()  # nothing was spawned
    assert subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout == before


@needs_netns
@pytest.mark.slow
@pytest.mark.e2e
def test_ctrl_c_and_a_killed_robot_leave_no_namespace_behind(tmp_path: Path, room_yaml: Path) -> None:
    """A real-time run in namespaces whose robot 0 is SIGKILLed, then Ctrl-C: exit 130, nothing of it left."""
    out = tmp_path / "int"
    before = signal.signal(signal.SIGINT, signal.default_int_handler)  # as a terminal's job, however pytest ran
    try:
        proc = subprocess.Popen([*FLEET, "up", "--map", str(room_yaml), "--robots", "3", "--clock", "realtime",
                                 "--speeds", "10", "--link-via", "netns", "--link", "rate 5mbit", "--kill", "0@1s",
                                 "--out", str(out), "--json", "--no-plot", "--quiet"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    finally:
        signal.signal(signal.SIGINT, before)
    try:
        deadline = time.monotonic() + 120
        while not (out / "world_state.npz").exists():  # the run is under way
            assert time.monotonic() < deadline and proc.poll() is None, "the fleet did not start"
            time.sleep(0.1)
        assert netns.leftovers(proc.pid)  # the namespaces are there while it runs
        time.sleep(2.0)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, stderr[-3000:]
    r = json.loads(stdout.strip().splitlines()[-1])
    assert r["reason"] == "stopped" and [k["robot"] for k in r["kills"]] == [0]
    assert netns.leftovers(proc.pid) == []
    assert_nothing_left(r)
