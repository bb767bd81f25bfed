"""Benchmark: the multi-process fleet (``fleet up``) against the in-process run.

For each map and robot count it runs real fleets (a world process, N robot
processes, the launcher's embedded Zenoh router):

1. lock-step, as fast as it goes, to 98%: start-up time (launch until every robot
   said hello), run time, decisions per second, Zenoh messages per second at the
   world, and each robot process's peak resident memory (RSS; shared library pages
   count in every process) and its unique memory (USS, what one more robot costs);
2. real time, every robot at ``--speed`` cells per second, for ``--window`` seconds:
   the sensing round trip each robot measures (action sent -> tick with its sensing
   back): p50 and p99 of every robot's round trips pooled, the worst robot's own
   p99 (all after each robot's first 10 ticks, which carry every other robot's first
   scan), and the worst single round trip including those.

Then the paper's setting in lock-step against the in-process run.

With ``--floor``, each real-time run is followed by the bare Zenoh round trip of the
same shape (``scripts/bench_transport.py``): the machine's own share of the latency.

    python scripts/bench_fleet.py [--maps room campus] [--robots 2 4 8 16 32] [--speed 10] [--window 10]
                                  [--rtt-runs K] [--floor]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_transport import floor_rtts

ROOT = Path(__file__).resolve().parents[1]
ROOM = ROOT.parent / "shared" / "maps" / "explore-bench" / "room.yaml"


def map_arg(name: str) -> str:
    return str(ROOM) if name == "room" else name


def robot_stats(out: Path) -> list[dict]:
    stats = []
    for log in sorted((out / "logs").glob("robot-*.log")):
        for line in log.read_text().splitlines():
            if line.startswith('{"robot_stats"'):
                stats.append(json.loads(line)["robot_stats"])
    return stats


def uss_mb(pid: int) -> float | None:
    """Unique memory of a process: its private pages (Linux ``smaps_rollup``)."""
    try:
        text = Path(f"/proc/{pid}/smaps_rollup").read_text()
    except OSError:
        return None
    kb = sum(int(line.split()[1]) for line in text.splitlines() if line.startswith(("Private_Clean", "Private_Dirty")))
    return kb / 1024


def sample_uss(out: Path, proc: subprocess.Popen) -> list[float]:
    """Largest USS seen for each robot process while the run lasts."""
    best: dict[int, float] = {}
    while proc.poll() is None:
        try:
            pids = json.loads((out / "fleet.json").read_text())["pids"]
        except (OSError, ValueError):
            time.sleep(0.05)
            continue
        for name, pid in pids.items():
            if name.startswith("robot"):
                v = uss_mb(pid)
                if v is not None:
                    best[pid] = max(best.get(pid, 0.0), v)
        time.sleep(0.2)
    return list(best.values())


def run_fleet(map_name: str, n: int, clock: str, extra: list[str], uss: bool = False) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        t0 = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-m", "fleet.cli", "up", "--map", map_arg(map_name), "--robots",
                                 str(n), "--clock", clock, "--out", str(out), "--json", "--no-plot", "--quiet",
                                 *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        unique = sample_uss(out, proc) if uss else []
        stdout, stderr = proc.communicate(timeout=3600)
        total = time.perf_counter() - t0
        if proc.returncode not in (0, 1):  # 1: stopped by --timeout before 98%
            raise RuntimeError(f"fleet up failed ({proc.returncode}): {stderr[-2000:]}")
        m = json.loads(stdout.strip().splitlines()[-1])
        m["uss_mb"] = unique
        m["total_s"] = total
        m["robot_stats"] = robot_stats(out)
        return m


def explore_wall(extra: list[str]) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        p = subprocess.run([sys.executable, "-m", "fleet.cli", "explore", "--map", str(ROOM), "--out", tmp,
                            "--json", "--no-plot", *extra], capture_output=True, text=True, timeout=600)
        return json.loads(p.stdout.strip().splitlines()[-1])["wall_s"]


def death_detection(repeats: int = 10) -> list[float]:
    """Seconds from SIGKILL of a robot process to its liveliness token vanishing at an observer."""
    import os
    import signal

    from fleet import messages as msg
    from fleet.transport import Node, free_port, make_config

    ep = f"tcp/127.0.0.1:{free_port()}"
    out = []
    with Node(make_config("router", listen=[ep])) as node:
        node.watch_liveliness(msg.key("lat", "alive", "robot", "*"), "alive")
        for i in range(repeats):
            proc = subprocess.Popen([sys.executable, "-m", "fleet.robot_node", "--run", "lat", "--robot", str(i),
                                     "--connect", ep], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            while (item := node.inbox.get(timeout=30)) is not None and not item.alive:
                pass
            t0 = time.perf_counter()
            os.kill(proc.pid, signal.SIGKILL)
            while (item := node.inbox.get(timeout=30)) is not None and item.alive:
                pass
            out.append(time.perf_counter() - t0)
            proc.wait()
    return out


def warm_explore() -> float:
    """The same episode in this process after a warm-up run (kernels already loaded)."""
    from agents.explore import Explorer
    from agents.policies import make_policy
    from world.maps import load_map
    from world.sim import World

    truth = load_map(ROOM)
    walls = []
    for _ in range(2):
        world = World(truth, [(60, 60), (150, 150)])
        walls.append(Explorer(world, [make_policy("greedy"), make_policy("greedy")]).run().wall_s)
    return walls[-1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--maps", nargs="+", default=["room", "campus"])
    p.add_argument("--robots", type=int, nargs="+", default=[2, 4, 8, 16, 32])
    p.add_argument("--speed", type=float, default=10.0, help="real-time runs: cells per second per robot")
    p.add_argument("--window", type=float, default=20.0, help="real-time runs: seconds measured")
    p.add_argument("--repeats", type=int, default=5, help="pairs of the lock-step vs in-process comparison")
    p.add_argument("--rtt-runs", type=int, default=1,
                   help="real-time runs (seeds 0..K-1) whose round trips are pooled (one run holds ~1000)")
    p.add_argument("--floor", action="store_true",
                   help="after each real-time run, the bare Zenoh round trip of the same shape (scripts/"
                        "bench_transport.py): what the machine itself adds at that moment")
    args = p.parse_args()

    print(f"greedy, seed 0; lock-step to 98%; real time at {args.speed:g} cells/s for {args.window:g} s")
    print("| map | robots | start-up s | lock-step run s | coverage | decisions/s | msgs/s at world | "
          "RSS/robot MB | USS/robot MB | RTT p50 ms | RTT p99 ms | worst robot's p99 ms | RTT max ms |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for map_name in args.maps:
        for n in args.robots:
            m = run_fleet(map_name, n, "lockstep", [], uss=True)
            rss = max(s["max_rss_mb"] for s in m["robot_stats"])
            uss = max(m["uss_mb"]) if m["uss_mb"] else float("nan")
            msgs = (m["messages_sent"] + m["messages_received"]) / m["wall_s"]
            st, per_run, floor, floor_per_run = [], [], [], []
            for seed in range(args.rtt_runs):
                rt = run_fleet(map_name, n, "realtime", ["--speeds", str(args.speed), "--timeout", str(args.window),
                                                         "--seed", str(seed)])
                run_st = [s for s in rt["robot_stats"] if s["rtt_ms_p50"] is not None]
                if not run_st:  # many robots on a small map: the start alone can cover 98%
                    print(f"<!-- {map_name}, {n} robots, seed {seed}: done after {rt['steps']} steps, "
                          "no round trip to measure -->", flush=True)
                    continue
                per_run.append(np.percentile(np.concatenate([s["rtt_ms"] for s in run_st]), 99))
                st += run_st
                if args.floor:
                    floor.append(floor_rtts(n, args.speed, window_s=args.window))
                    floor_per_run.append(np.percentile(floor[-1], 99))
            pooled = np.concatenate([s["rtt_ms"] for s in st]) if st else np.empty(0)
            if args.rtt_runs > 1:
                over = 100 * (pooled > 5).sum() / max(pooled.size, 1)
                print(f"<!-- {map_name}, {n} robots: {pooled.size} round trips in {args.rtt_runs} runs; p99 per run "
                      f"{', '.join(f'{v:.2f}' for v in per_run)} ms; over 5 ms: {over:.2f}% -->", flush=True)
            if floor:
                bare = np.concatenate(floor)
                print(f"<!-- {map_name}, {n} robots: bare transport floor after each run, {bare.size} round trips: "
                      f"p50 {np.percentile(bare, 50):.2f} ms, p99 {np.percentile(bare, 99):.2f} ms; p99 per run "
                      f"{', '.join(f'{v:.2f}' for v in floor_per_run)} ms -->", flush=True)
            p50, p99 = np.percentile(pooled, [50, 99]) if pooled.size else (np.nan, np.nan)
            robot_p99 = max((s["rtt_ms_p99"] for s in st), default=np.nan)
            worst = max((s["rtt_ms_max"] for s in st), default=np.nan)
            print(f"| {m['map_name']} | {n} | {m['startup_s']:.2f} | {m['wall_s']:.2f} | {m['coverage']:.3f} | "
                  f"{m['decisions'] / m['wall_s']:.0f} | {msgs:.0f} | {rss:.0f} | {uss:.0f} | {p50:.2f} | "
                  f"{p99:.2f} | {robot_p99:.2f} | {worst:.0f} |", flush=True)

    lat = sorted(death_detection())
    print(f"\nrobot death seen through liveliness (SIGKILL -> token gone), {len(lat)} kills: "
          f"median {1e3 * statistics.median(lat):.1f} ms, max {1e3 * lat[-1]:.1f} ms")

    # Fleet and in-process runs alternate, so each ratio compares two runs a second apart
    # on this shared machine, whose speed drifts by tens of percent within the hour.
    starts = ["--starts", "60,60", "150,150"]
    pairs = [(run_fleet("room", 2, "lockstep", starts)["wall_s"], explore_wall(starts)) for _ in range(args.repeats)]
    ratios = [fleet_s / explore_s for fleet_s, explore_s in pairs]
    warm = statistics.median(warm_explore() for _ in range(args.repeats))
    up, ex = statistics.median(p[0] for p in pairs), statistics.median(p[1] for p in pairs)
    print(f"\nroom, 2 robots at (60,60) (150,150), greedy, {args.repeats} alternating pairs: lock-step fleet run "
          f"median {up:.3f} s; 'fleet explore' (a fresh process) median {ex:.3f} s; "
          f"ratio per pair {', '.join(f'{r:.1f}' for r in ratios)} -> median {statistics.median(ratios):.1f}x; "
          f"in-process with kernels loaded {warm:.3f} s -> {up / warm:.1f}x")


if __name__ == "__main__":
    main()
