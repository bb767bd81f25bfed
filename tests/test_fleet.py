"""The fleet end to end: real processes, real Zenoh sessions on loopback, real signals."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fleet import messages as m
from fleet.testing import fuzzing
from fleet.transport import Node, free_port, make_config

from .conftest import COMPARED, FLEET, STARTS, last_json, run_fleet, trajectories
from .netns import netns_available, run_across, two_hosts


def assert_no_orphans(metrics: dict) -> None:
    for proc in metrics["processes"]:
        with pytest.raises(ProcessLookupError):
            os.kill(proc["pid"], 0)


@pytest.mark.parametrize(("policy", "links"), [("greedy", []), ("cost_function", []),
                                               ("cost_function", ["--comm-range", "60", "--drop-rate", "0.2"])])
@pytest.mark.slow
@pytest.mark.e2e
def test_lockstep_equals_in_process(tmp_path: Path, room_yaml: Path, policy: str, links: list[str]) -> None:
    common = ["--map", str(room_yaml), "--starts", *STARTS, "--policy", policy, "--json", "--no-plot", *links]
    ex = run_fleet("explore", *common, "--out", str(tmp_path / "explore"))
    up = run_fleet("up", *common, "--out", str(tmp_path / "up"), "--quiet")
    assert ex.returncode == 0, ex.stderr
    assert up.returncode == 0, up.stderr
    a, b = last_json(ex), last_json(up)
    for k in COMPARED:
        assert a[k] == b[k], k
    for ra, rb in zip(a["robots"], b["robots"], strict=True):
        assert (ra["path_length"], ra["cells_observed"], ra["moves"]) == (rb["path_length"], rb["cells_observed"],
                                                                           rb["moves"])
    assert trajectories(tmp_path / "explore") == trajectories(tmp_path / "up")
    assert b["clock"] == "lockstep" and b["rejected_total"] == 0
    pids = {p["pid"] for p in b["processes"]}
    assert len(pids) == 3 and os.getpid() not in pids  # a world and two robots, each its own process
    assert all(p["exit_code"] == 0 for p in b["processes"])
    assert_no_orphans(b)


@pytest.mark.slow
@pytest.mark.e2e
def test_killed_robot_others_finish(tmp_path: Path, room_yaml: Path) -> None:
    p = run_fleet("up", "--map", str(room_yaml), "--robots", "3", "--kill", "1@0.3", "--out", str(tmp_path / "k"),
                  "--json", "--no-plot", "--quiet")
    assert p.returncode == 0, p.stderr
    r = last_json(p)
    assert r["reason"] == "coverage" and r["coverage"] >= 0.98
    procs = {q["name"]: q for q in r["processes"]}
    assert procs["robot-1"]["signal"] == "SIGKILL" and procs["robot-1"]["killed_by_launcher"]
    assert procs["robot-0"]["exit_code"] == 0 and procs["robot-2"]["exit_code"] == 0
    died = [e for e in r["events"] if e["event"] == "died"]
    assert [e["robot"] for e in died] == [1] and 0.3 <= died[0]["coverage"] < 0.98
    assert r["kills"][0]["robot"] == 1
    dead = next(x for x in r["robots"] if x["robot"] == 1)
    assert not dead["alive"] and dead["cells_observed"] > 0  # its map contributions stay
    assert_no_orphans(r)


@pytest.mark.slow
@pytest.mark.e2e
def test_all_robots_killed(tmp_path: Path, room_yaml: Path) -> None:
    p = run_fleet("up", "--map", str(room_yaml), "--robots", "2", "--kill", "0@0.2", "--kill", "1@0.2",
                  "--out", str(tmp_path / "all"), "--json", "--no-plot")
    assert p.returncode == 1
    assert "every robot died" in p.stderr
    r = last_json(p)
    assert r["reason"] == "no_robots" and r["coverage"] < 0.98
    assert json.loads((tmp_path / "all" / "metrics.json").read_text())["reason"] == "no_robots"
    assert_no_orphans(r)


@pytest.mark.slow
@pytest.mark.e2e
def test_realtime_robots_at_different_speeds(tmp_path: Path, room_yaml: Path) -> None:
    p = run_fleet("up", "--map", str(room_yaml), "--starts", *STARTS, "--clock", "realtime", "--speeds", "400", "150",
                  "--out", str(tmp_path / "rt"), "--json", "--no-plot", "--quiet")
    assert p.returncode == 0, p.stderr
    r = last_json(p)
    assert r["clock"] == "realtime" and r["coverage"] >= 0.98 and r["d98"] is not None
    fast, slow = r["robots"]
    assert fast["moves"] > 1.5 * slow["moves"]
    assert_no_orphans(r)


def start_background_fleet(tmp_path: Path, room_yaml: Path, *extra: str) -> tuple[subprocess.Popen, Path]:
    out = tmp_path / "bg"
    proc = subprocess.Popen([*FLEET, "up", "--map", str(room_yaml), "--robots", "2", "--clock", "realtime",
                             "--speeds", "40", "--out", str(out), "--json", "--no-plot", "--quiet", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not (out / "fleet.json").exists():
        assert time.monotonic() < deadline and proc.poll() is None, "fleet did not start"
        time.sleep(0.1)
    return proc, out


def wait_for_status(out: Path, predicate, timeout: float = 60) -> m.Status:
    info = json.loads((out / "fleet.json").read_text())
    with Node(make_config("client", connect=info["connect"])) as node:
        node.subscribe(m.key(info["run"], "world", "status"), "status")
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            item = node.inbox.get(timeout=0.5)
            if item is not None:
                st = m.decode(item.payload, m.Status)
                if predicate(st):
                    return st
    raise AssertionError("the fleet never reached the expected state")


@pytest.mark.slow
@pytest.mark.e2e
def test_join_and_kill_from_another_terminal(tmp_path: Path, room_yaml: Path) -> None:
    proc, out = start_background_fleet(tmp_path, room_yaml)
    try:
        wait_for_status(out, lambda st: st.coverage > 0.1 and len(st.alive) == 2)
        joiner = subprocess.Popen([*FLEET, "join", "--fleet", str(out), "--speed", "40"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        wait_for_status(out, lambda st: 2 in st.alive)
        k = run_fleet("kill", "0", "--fleet", str(out), timeout=30)
        assert k.returncode == 0, k.stderr
        assert run_fleet("kill", "9", "--fleet", str(out), timeout=30).returncode == 1  # no such robot
        stdout, stderr = proc.communicate(timeout=180)
        assert joiner.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    r = json.loads(stdout.strip().splitlines()[-1])
    events = [(e["event"], e["robot"]) for e in r["events"]]
    assert ("joined", 2) in events and ("died", 0) in events
    assert r["coverage"] >= 0.98
    joined = next(x for x in r["robots"] if x["robot"] == 2)
    assert joined["path_length"] > 0 and joined["cells_observed"] > 0
    assert_no_orphans(r)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
@pytest.mark.slow
@pytest.mark.e2e
def test_ctrl_c_stops_the_fleet_and_writes_results(tmp_path: Path, room_yaml: Path, sig: signal.Signals) -> None:
    # A shell starts background jobs with SIGINT ignored, and a child inherits that (Python then never raises
    # KeyboardInterrupt): give the fleet a default disposition, as a terminal would, however pytest was started.
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        proc, out = start_background_fleet(tmp_path, room_yaml)
    finally:
        signal.signal(signal.SIGINT, before)
    try:
        wait_for_status(out, lambda st: st.coverage > 0.05)
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    r = json.loads((out / "metrics.json").read_text())
    assert r["reason"] == "stopped" and 0.05 <= r["coverage"] < 0.98
    assert (out / "trajectories.csv").exists()
    assert_no_orphans(r)


@pytest.mark.slow
@pytest.mark.e2e
def test_ctrl_c_while_the_world_is_starting_still_stops_the_run(tmp_path: Path, room_yaml: Path) -> None:
    """Ctrl-C as soon as the processes are spawned, before the world has subscribed: a lone stop reached no one
    and the run went on to its end (minutes at 5 cells/s); the launcher repeats it until the world ends."""
    out = tmp_path / "early"
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        proc = subprocess.Popen([*FLEET, "up", "--map", str(room_yaml), "--robots", "2", "--clock", "realtime",
                                 "--speeds", "5", "--out", str(out), "--json", "--no-plot", "--quiet"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    finally:
        signal.signal(signal.SIGINT, before)
    try:
        deadline = time.monotonic() + 60
        while not (out / "fleet.json").exists():
            assert time.monotonic() < deadline and proc.poll() is None, "fleet did not start"
            time.sleep(0.05)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=90)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, stderr[-3000:]
    assert took < 30, f"fleet up took {took:.1f} s to end after Ctrl-C"
    r = json.loads(stdout.strip().splitlines()[-1])
    assert r["reason"] == "stopped"
    assert_no_orphans(r)


@pytest.mark.slow
@pytest.mark.e2e
def test_malformed_traffic_on_every_key_is_dropped(tmp_path: Path, room_yaml: Path) -> None:
    run, port = "fuzzrun", free_port()
    ep = f"tcp/127.0.0.1:{port}"
    clean = run_fleet("explore", "--map", str(room_yaml), "--starts", *STARTS, "--json", "--no-plot",
                      "--out", str(tmp_path / "clean"))
    proc = subprocess.Popen([*FLEET, "up", "--map", str(room_yaml), "--starts", *STARTS, "--run", run,
                             "--listen", ep, "--out", str(tmp_path / "fuzz"), "--json", "--no-plot", "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    rng = np.random.default_rng(1)
    kinds: set[str] = set()
    sniffed: list[tuple[str, bytes]] = []
    try:
        with Node(make_config("client", connect=[ep])) as node:
            node.subscribe(m.key(run, "robot", "*", "action"), "sniff")
            while proc.poll() is None:
                while (item := node.inbox.get(timeout=0)) is not None:
                    sniffed = [*sniffed[-3:], (item.key, item.payload)]
                for kind, key, payload in fuzzing.payloads(run, 2, (250, 250), rng, sniffed):
                    node.put_raw(key, payload)
                    kinds.add(kind)
                time.sleep(0.01)
        stdout, stderr = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    r = json.loads(stdout.strip().splitlines()[-1])
    assert kinds >= set(fuzzing.KINDS) - {"replay", "wall_move"} and r["rejected_total"] > 0
    a = last_json(clean)
    for k in COMPARED:
        assert a[k] == r[k], k
    assert trajectories(tmp_path / "clean") == trajectories(tmp_path / "fuzz")
    assert all(p["exit_code"] == 0 for p in r["processes"])  # every process stayed up
    assert_no_orphans(r)


@pytest.mark.skipif(bool(netns_available()), reason=netns_available() or "ok")
@pytest.mark.slow
@pytest.mark.e2e
def test_multi_host_world_and_robots_in_two_namespaces(tmp_path: Path, room_yaml: Path) -> None:
    procs: list[subprocess.Popen] = []
    with two_hosts("fleet", "10.211.0", procs) as (a, b):
        out = tmp_path / "mh"
        r = run_across(a, b, "10.211.0", room_yaml, out, procs)
        assert r["reason"] == "coverage" and r["coverage"] >= 0.98
        assert len({x["pid"] for x in r["robots"]}) == 2


def test_robot_process_imports_neither_torch_nor_scipy() -> None:
    """A robot process stays small: no torch (actors run in numpy) and no scipy (the simulator's)."""
    code = "import sys, fleet.robot_node, agents.policies; print('torch' in sys.modules, 'scipy' in sys.modules)"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "False False"


@pytest.mark.slow
@pytest.mark.e2e
def test_world_killed_and_restarted_from_its_saved_state(tmp_path: Path, room_yaml: Path) -> None:
    out = tmp_path / "wr"
    p = run_fleet("up", "--map", str(room_yaml), "--starts", *STARTS, "--kill", "world@0.5", "--out", str(out),
                  "--json", "--no-plot", "--quiet")
    assert p.returncode == 0, p.stderr
    r = last_json(p)
    assert r["reason"] == "coverage" and r["coverage"] >= 0.98
    (restart,) = r["world_restarts"]
    assert restart["signal"] == "SIGKILL" and restart["coverage"] >= 0.5
    event = next(e for e in r["events"] if e["event"] == "world restarted")
    assert 0 < event["step"] < r["steps"]  # resumed from a state saved before the crash, then went on
    with (out / "coverage.csv").open() as f:
        steps = [int(row["step"]) for row in csv.DictReader(f)]
    assert steps == list(range(r["steps"] + 1))  # the metrics include the part before the crash
    with (out / "goals.csv").open() as f:
        goal_steps = [int(row["step"]) for row in csv.DictReader(f)]
    assert min(goal_steps) < event["step"] < max(goal_steps)  # so do the goals
    names = {x["name"]: x for x in r["processes"]}
    assert names["world"]["signal"] == "SIGKILL" and names["world-1"]["exit_code"] == 0
    assert names["robot-0"]["exit_code"] == 0 and names["robot-1"]["exit_code"] == 0  # they waited for it
    assert_no_orphans(r)


def test_corrupt_world_state_is_a_clear_error(tmp_path: Path, room_yaml: Path) -> None:
    bad = tmp_path / "world_state.npz"
    bad.write_bytes(b"PK\x03\x04 truncated")
    p = run_fleet("world", "--run", "ws", "--map", str(room_yaml), "--robots", "2", "--resume", str(bad),
                  "--listen", f"tcp/127.0.0.1:{free_port()}", "--out", str(tmp_path / "o"), timeout=60)
    assert p.returncode == 2 and "not a readable world state" in p.stderr and "Traceback" not in p.stderr


def pids_gone(out: Path) -> None:
    """Every process the launcher listed in fleet.json has ended (it reaped them)."""
    for pid in json.loads((out / "fleet.json").read_text())["pids"].values():
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


@pytest.mark.slow
def test_a_robot_that_dies_at_start_up_stops_the_run(tmp_path: Path) -> None:
    """Without the check the world would wait --startup-timeout (120 s) for a robot that is gone."""
    out = tmp_path / "rd"
    p = run_fleet("up", "--map", "office", "--policy", "learned", "--weights", str(tmp_path / "missing"),
                  "--out", str(out), "--quiet", timeout=120)
    assert p.returncode == 1
    assert "robot-" in p.stderr and "could not start" in p.stderr
    assert "missing: file not found" in p.stderr  # the end of the robot's own log says why
    pids_gone(out)


@pytest.mark.slow
def test_a_world_that_dies_at_start_up_stops_the_run(tmp_path: Path) -> None:
    """The world's own parser refuses a negative step limit even when a launcher generated it."""
    from fleet.launcher import ChildFailed, Launch, up
    from fleet.settings import WorldSettings

    out = tmp_path / "wd"
    launch = Launch(robots=2, policy="greedy", out=out, world=WorldSettings(map="office", max_steps=-1), quiet=True)
    with pytest.raises(ChildFailed) as failed:
        up(launch)
    text = str(failed.value)
    assert text.startswith("world (pid") and "exit 2" in text
    assert "--max-steps: expected a non-negative integer, got -1" in text
    pids_gone(out)
