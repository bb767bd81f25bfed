"""Chaos runs: fleets of 4 to 8 robot processes on varied maps, random SIGKILLs and random rejoins.

Each run is a real ``fleet up`` (free-running clock, each robot at 20-40 cells/s,
greedy) with ``--kill ID@FRACTION``
rules drawn at random, while this process watches the run's status and starts
``fleet join`` robots at random coverage points, and a sniffer session logs every
map delta the robots publish. After each run it checks:

- a run in which at least one robot survived reached 98% coverage;
- no cell that any robot published is missing from the fused map (``fused_map.npy``);
- no process of the run is left (every PID dead, nothing running with the run's name).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fleet import messages as m
from fleet.options import option_words
from fleet.transport import Node, free_port, make_config
from world.grid import UNKNOWN
from world.maps import bundled_maps
from world.splits import EXPLORE_BENCH_DIR as EXPLORE_BENCH


def chaos_maps() -> list[str]:
    """The bundled maps below 1000x1000 plus the Explore-Bench maps where they are.

    ``office_cluttered`` is left out: the insides of its clutter blocks count as
    explorable but no sensor ever sees them, so it tops out below the 98% checked here.
    """
    maps = [n for n in bundled_maps() if n not in ("campus", "office_cluttered")]
    return maps + [str(p) for p in sorted(EXPLORE_BENCH.glob("*.yaml"))]


@dataclass
class RunReport:
    """What one chaos run did and what the checks found."""

    run: str
    map: str
    robots: int
    kills: int = 0
    rejoins: int = 0
    survivors: int = 0
    completed: bool = False
    reason: str = ""
    published_cells: int = 0
    cells_lost: int = 0
    leftover_processes: list[int] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return (self.completed or self.survivors == 0) and self.cells_lost == 0 and not self.leftover_processes


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _processes_naming(run: str) -> list[int]:
    """PIDs whose command line names this run (there must be none once it ended)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            words = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if run.encode() in words and any(b"fleet" in w for w in words):
            found.append(int(entry.name))
    return found


def sniff(fleet: subprocess.Popen, endpoint: str, run: str,
          on_status: Callable[[m.Status], None] | None = None) -> list[np.ndarray]:
    """The cell indices of every map delta the robots of ``run`` publish until ``fleet`` ends (a session on
    ``endpoint``); ``on_status`` sees each world status meanwhile."""
    published: list[np.ndarray] = []
    with Node(make_config("client", connect=[endpoint])) as node:
        node.subscribe(m.key(run, "robot", "*", "action"), "action")
        node.subscribe(m.key(run, "world", "status"), "status")
        while fleet.poll() is None:
            item = node.inbox.get(timeout=0.05)
            if item is None:
                continue
            try:
                if item.tag == "action":
                    a = m.decode(item.payload, m.Action)
                    if len(a.delta):
                        published.append(a.delta.index)
                elif item.tag == "status" and on_status is not None:
                    on_status(m.decode(item.payload, m.Status))
            except m.MessageError:
                continue
        while (item := node.inbox.get(timeout=0.2)) is not None:  # the last deltas in flight
            if item.tag == "action":
                a = m.decode(item.payload, m.Action)
                if len(a.delta):
                    published.append(a.delta.index)
    return published


def cells_lost(published: list[np.ndarray], run_out: Path) -> tuple[int, int]:
    """(cells published, cells of those still unknown in the run's ``fused_map.npy``): the second must be 0."""
    cells = np.unique(np.concatenate(published)) if published else np.zeros(0, np.int64)
    fused = np.load(run_out / "fused_map.npy", allow_pickle=False).ravel()
    return int(cells.size), int(np.count_nonzero(fused[cells] == UNKNOWN))


def leftover_processes(run: str, pids: list[int]) -> list[int]:
    """PIDs of ``pids`` still alive, and any process whose command line names ``run``: none once a run ended."""
    return [p for p in pids if _alive(p)] + _processes_naming(run)


def chaos_run(i: int, rng: np.random.Generator, out: Path, timeout_s: float = 240.0) -> RunReport:
    """One run with random kills and rejoins, then the checks."""
    maps = chaos_maps()
    rep = RunReport(f"chaos{os.getpid()}x{i}", maps[int(rng.integers(len(maps)))], int(rng.integers(4, 9)))
    kills = sorted(rng.choice(rep.robots, size=int(rng.integers(1, rep.robots + 1)), replace=False).tolist())
    kill_rules = [f"{u}@{rng.uniform(0.05, 0.9):.3f}" for u in kills]
    rejoin_at = sorted(rng.uniform(0.1, 0.85, size=int(rng.integers(0, 3))).tolist())
    ep = f"tcp/127.0.0.1:{free_port()}"
    run_out = out / rep.run
    cmd = [sys.executable, "-m", "fleet.cli", "up",
           *option_words(map=rep.map, robots=rep.robots, seed=i, run=rep.run, listen=[ep], out=run_out, json=True,
                         no_plot=True, quiet=True, clock="realtime",
                         speeds=[f"{v:.0f}" for v in rng.uniform(20, 40, size=rep.robots)], timeout=timeout_s,
                         kill=kill_rules)]
    t0 = time.monotonic()
    fleet = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    joiners: list[subprocess.Popen] = []

    def on_status(st: m.Status) -> None:
        if rejoin_at and st.coverage >= rejoin_at[0] and not st.done:
            rejoin_at.pop(0)
            joiners.append(subprocess.Popen(
                [sys.executable, "-m", "fleet.cli", "join",
                 *option_words(run=rep.run, connect=[ep], seed=int(rng.integers(1 << 30)))],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))

    try:
        published = sniff(fleet, ep, rep.run, on_status)
        stdout, _ = fleet.communicate(timeout=30)
    finally:
        if fleet.poll() is None:
            fleet.kill()
            fleet.wait()
        for j in joiners:  # a joiner started just as the run ended finds no fleet: it is stopped, not waited for
            try:
                j.wait(timeout=5)
            except subprocess.TimeoutExpired:
                j.terminate()
                j.wait()
    rep.wall_s = time.monotonic() - t0
    metrics = json.loads(stdout.strip().splitlines()[-1]) if stdout.strip() else json.loads(
        (run_out / "metrics.json").read_text())
    rep.kills = len(metrics.get("kills", []))
    rep.rejoins = sum(1 for e in metrics.get("events", []) if e["event"] == "joined")
    rep.survivors = sum(1 for r in metrics.get("robots", []) if r.get("alive"))
    rep.reason = metrics.get("reason", "")
    rep.completed = rep.reason == "coverage"
    rep.published_cells, rep.cells_lost = cells_lost(published, run_out)
    pids = [p["pid"] for p in metrics.get("processes", [])] + [j.pid for j in joiners]
    rep.leftover_processes = leftover_processes(rep.run, pids)
    return rep


def chaos(runs: int, seed: int, out: Path, progress=None) -> list[RunReport]:
    rng = np.random.default_rng(seed)
    reports = []
    for i in range(runs):
        reports.append(chaos_run(i, rng, out))
        if progress is not None:
            progress(reports[-1])
    return reports


def summary(reports: list[RunReport]) -> dict:
    return {"runs": len(reports), "kills": sum(r.kills for r in reports), "rejoins": sum(r.rejoins for r in reports),
            "runs_with_survivors": sum(r.survivors > 0 for r in reports),
            "completed": sum(r.completed for r in reports),
            "survivor_runs_not_completed": sum(r.survivors > 0 and not r.completed for r in reports),
            "cells_published": sum(r.published_cells for r in reports),
            "cells_lost": sum(r.cells_lost for r in reports),
            "leftover_processes": sum(len(r.leftover_processes) for r in reports),
            "failed_runs": [r.run for r in reports if not r.ok]}
