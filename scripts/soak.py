"""Soak: a free-running fleet on a large map for minutes, with periodic SIGKILLs and rejoins.

    python scripts/soak.py [--minutes 10] [--robots 16] [--map campus] [--kill-every 60]

Runs ``fleet up --clock realtime`` (target coverage above 100%, so the fleet runs
until the time limit), SIGKILLs a random robot process every ``--kill-every``
seconds and starts a ``fleet join`` robot 10 s later. Prints the resident memory of
every process shortly after the start and at the end (growth must stay under
``--max-growth-mb``), the world's message rates, and what was dropped or rejected.
Exit code 1 if a bound is broken or a process died unasked.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--robots", type=int, default=16)
    p.add_argument("--map", default="campus")
    p.add_argument("--speed", type=float, default=3.0, help="cells per second per robot")
    p.add_argument("--kill-every", type=float, default=60.0)
    p.add_argument("--warmup", type=float, default=30.0, help="seconds before memory is first read and kills begin")
    p.add_argument("--max-growth-mb", type=float, default=30.0)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    rng = np.random.default_rng(args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "soak"
        limit = args.minutes * 60
        fleet = subprocess.Popen([sys.executable, "-m", "fleet.cli", "up", "--map", args.map, "--robots",
                                  str(args.robots), "--clock", "realtime", "--speeds", str(args.speed),
                                  "--target-coverage", "1.01", "--timeout", str(limit), "--seed", str(args.seed),
                                  "--out", str(out), "--json", "--quiet", "--no-plot"],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        while not (out / "fleet.json").exists():
            if fleet.poll() is not None:
                print(fleet.stderr.read(), file=sys.stderr)
                return 1
            time.sleep(0.2)
        time.sleep(args.warmup)  # steady state: every robot has started and warmed up
        info = json.loads((out / "fleet.json").read_text())
        start_mem = {name: rss_mb(pid) for name, pid in info["pids"].items()}
        t0, kills, joins, joiners = time.monotonic(), [], 0, []
        next_kill, next_join = t0 + args.kill_every, None
        last_mem = dict(start_mem)
        while fleet.poll() is None:
            now = time.monotonic()
            if now >= next_kill:
                live = {k: v for k, v in json.loads((out / "fleet.json").read_text())["pids"].items()
                        if k.startswith("robot-") and rss_mb(v) is not None}
                if live:
                    name = sorted(live)[int(rng.integers(len(live)))]
                    os.kill(live[name], signal.SIGKILL)
                    kills.append(name)
                next_kill, next_join = now + args.kill_every, now + 10.0
            if next_join is not None and now >= next_join:
                joiners.append(subprocess.Popen([sys.executable, "-m", "fleet.cli", "join", "--fleet", str(out),
                                                 "--speed", str(args.speed), "--seed", str(joins)],
                                                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True))
                joins, next_join = joins + 1, None
            time.sleep(0.5)
            now_mem = {name: rss_mb(pid) for name, pid in info["pids"].items()}
            now_mem |= {f"joined-{i}": rss_mb(j.pid) for i, j in enumerate(joiners)}
            dead = set(kills)
            last_mem |= {k: v for k, v in now_mem.items() if v is not None and k not in dead}
        stdout, _ = fleet.communicate(timeout=60)
        for j in joiners:
            j.wait(timeout=60)
    m = json.loads(stdout.strip().splitlines()[-1])
    wall = m["wall_s"]
    print(f"soak: {args.map} {m['map_shape']}, {args.robots} robots at {args.speed} cells/s, free-running, "
          f"{wall / 60:.1f} min; {len(kills)} kills, {joins} rejoins; coverage {m['coverage']:.1%}")
    print(f"| process | RSS after {args.warmup:g} s MB | RSS at end MB | growth MB |")
    print("|---|---|---|---|")
    worst = 0.0
    for name, start in start_mem.items():
        end = last_mem.get(name)
        if start is None or end is None or name in kills:
            continue
        worst = max(worst, end - start)
        print(f"| {name} | {start:.0f} | {end:.0f} | {end - start:+.1f} |")
    survivors = [n for n in start_mem if n.startswith("robot-") and n not in kills]
    print(f"largest growth of any process that lived to the end: {worst:+.1f} MB "
          f"(bound {args.max_growth_mb:.0f} MB); {len(survivors)} original robots lived to the end")
    print(f"world messages: sent {m['messages_sent']} ({m['messages_sent'] / wall:.0f}/s), "
          f"received {m['messages_received']} ({m['messages_received'] / wall:.0f}/s); "
          f"dropped (inbox full) {m['inbox_dropped']}; rejected {m['rejected_total']} {m['rejected']}")
    # Killed robots end by our SIGKILL; the world ends with exit 1 when the time limit stops it.
    died_unasked = [p["name"] for p in m["processes"] if p["name"] not in kills and (
        p["signal"] is not None or p["exit_code"] not in ((0, 1) if p["name"] == "world" else (0,)))]
    print(f"processes that died unasked: {died_unasked or 'none'}")
    return 1 if worst > args.max_growth_mb or died_unasked or m["inbox_dropped"] else 0


if __name__ == "__main__":
    sys.exit(main())
