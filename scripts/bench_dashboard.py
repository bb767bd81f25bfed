"""Dashboard load: a free-running fleet and ``fleet watch``, measured by a websocket client.

    python scripts/bench_dashboard.py [--cases office:8 campus:32] [--seconds 20]

For each case (map:robots) it starts the fleet (free-running, 10 cells/s per robot)
and the dashboard process, connects as a browser would, and prints: the size of
the first frame (the whole map), updates received per second (the target is the
server's 10/s), the mean and largest update size, and the dashboard process's CPU
share and memory.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import subprocess
import sys
import time
from pathlib import Path

import aiohttp

from fleet.transport import free_port


def proc_stats(pid: int) -> tuple[float, float]:
    """(CPU seconds, RSS MB) of a process."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    cpu = (int(fields[11]) + int(fields[12])) / 100.0
    rss = next(int(x.split()[1]) for x in Path(f"/proc/{pid}/status").read_text().splitlines()
               if x.startswith("VmRSS:")) / 1024
    return cpu, rss


async def measure(port: int, seconds: float) -> dict:
    async with aiohttp.ClientSession() as s:
        for _ in range(300):
            try:
                await s.get(f"http://127.0.0.1:{port}/")
                break
            except aiohttp.ClientError:
                await asyncio.sleep(0.2)
        async with s.ws_connect(f"http://127.0.0.1:{port}/ws", max_msg_size=0) as ws:
            first = await ws.receive()
            sizes, t0 = [], time.monotonic()
            while time.monotonic() - t0 < seconds:
                m = await ws.receive()
                sizes.append(len(m.data))
            return {"init_kb": len(first.data) / 1024, "updates_per_s": len(sizes) / (time.monotonic() - t0),
                    "mean_kb": sum(sizes) / len(sizes) / 1024, "max_kb": max(sizes) / 1024}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", nargs="+", default=["office:8", "campus:32"])
    p.add_argument("--seconds", type=float, default=20.0)
    args = p.parse_args()
    print("| map | robots | first frame KB | updates/s | mean update KB | max update KB | dashboard CPU % | RSS MB |")
    print("|---|---|---|---|---|---|---|---|")
    for case in args.cases:
        name, robots = case.split(":")
        ep, port = f"tcp/127.0.0.1:{free_port()}", free_port()
        fleet = subprocess.Popen([sys.executable, "-m", "fleet.cli", "up", "--map", name, "--robots", robots,
                                  "--clock", "realtime", "--speeds", "10", "--listen", ep, "--run", f"bd{robots}",
                                  "--target-coverage", "1.01", "--timeout", str(args.seconds + 60), "--quiet",
                                  "--no-plot", "--out", f"/tmp/bench_dashboard_{name}"],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        dash = subprocess.Popen([sys.executable, "-m", "fleet.cli", "watch", "--run", f"bd{robots}", "--connect", ep,
                                 "--port", str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            time.sleep(5.0)
            cpu0, _ = proc_stats(dash.pid)
            t0 = time.monotonic()
            r = asyncio.run(measure(port, args.seconds))
            cpu1, rss = proc_stats(dash.pid)
            r["cpu_pct"] = 100 * (cpu1 - cpu0) / (time.monotonic() - t0)
        finally:
            for proc in (dash, fleet):
                proc.terminate()
                proc.wait(timeout=60)
        print(f"| {name} | {robots} | {r['init_kb']:.0f} | {r['updates_per_s']:.1f} | {r['mean_kb']:.1f} | "
              f"{r['max_kb']:.1f} | {r['cpu_pct']:.0f} | {rss:.0f} |", flush=True)
    print(json.dumps({"note": "updates/s near 10 means the server keeps its pace"}))


if __name__ == "__main__":
    main()
