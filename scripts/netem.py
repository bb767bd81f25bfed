"""Issue 21's targets in one run: fleets on the room map behind emulated links; prints a markdown table.

    python scripts/netem.py [--map ../shared/maps/explore-bench/room.yaml] [--out DIR] [--only NAME ...]

Every run is a real ``fleet up --json`` (userspace relays, :mod:`fleet.link`) watched by a session that
records each map delta the robots publish (as ``scripts/chaos.py`` does): cells lost are published cells
still unknown in the fused map, leftover processes are the run's PIDs still alive or any process naming the
run once ``fleet up`` returned. Lock-step runs are compared with the clean lock-step run (coverage, D90,
D98, overlap, steps, distance, decisions, trajectories). Exit code 1 if a target is missed.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from fleet.testing.chaos import cells_lost, leftover_processes, sniff
from fleet.transport import free_port

ROOT = Path(__file__).resolve().parent.parent
ROOM = ROOT.parent / "shared" / "maps" / "explore-bench" / "room.yaml"
STARTS = ["60,60", "150,150"]
COMPARED = ("coverage", "d90", "d98", "overlap", "steps", "distance", "decisions")
LOSSY = "delay 100ms jitter 20ms loss 20%"
PARTITION = "1@0.5:10"
FOUR = "delay 50ms loss 5%"


@dataclass
class Case:
    """One ``fleet up`` of the table: its name, its extra arguments, and the clean run it is compared with."""

    name: str
    args: list[str]
    robots: int = 2
    baseline: str | None = None


CASES = [
    Case("lock-step clean", []),
    Case("lock-step lossy", ["--link", LOSSY], baseline="lock-step clean"),
    Case("lock-step partition", ["--partition", PARTITION], baseline="lock-step clean"),
    Case("real-time lossy", ["--clock", "realtime", "--link", LOSSY]),
    Case("real-time partition", ["--clock", "realtime", "--speeds", "40", "--partition", PARTITION]),
    Case("4 robots clean", [], robots=4),
    Case("4 robots lossy", ["--link", FOUR], robots=4, baseline="4 robots clean"),
]


def machine() -> str:
    """This machine in a few words: CPU model, cores, kernel."""
    model = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                  if line.startswith("model name")), platform.processor() or "unknown CPU")
    return f"{model}, {os.cpu_count()} cores, Linux {platform.release()}, Python {platform.python_version()}"


def run_case(case: Case, room: Path, out: Path, index: int) -> dict:
    """Run one case; its ``fleet up`` results plus what the sniffer and the process check found."""
    run = f"netem{os.getpid()}x{index}"
    ep = f"tcp/127.0.0.1:{free_port()}"
    folder = out / run
    starts = ["--starts", *STARTS] if case.robots == 2 else ["--robots", str(case.robots)]
    cmd = [sys.executable, "-m", "fleet.cli", "up", "--map", str(room), *starts, *case.args, "--run", run,
           "--listen", ep, "--out", str(folder), "--json", "--no-plot", "--quiet", "--timeout", "900"]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        published = sniff(proc, ep, run)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    elapsed = time.monotonic() - t0
    if not stdout.strip():
        raise RuntimeError(f"{case.name}: fleet up gave no results (exit {proc.returncode}):\n{stderr[-2000:]}")
    r = json.loads(stdout.strip().splitlines()[-1])
    r["exit"] = proc.returncode
    r["elapsed_s"] = elapsed
    r["published"], r["cells_lost"] = cells_lost(published, folder)
    r["leftover"] = leftover_processes(run, [p["pid"] for p in r["processes"]])
    r["trajectories"] = (folder / "trajectories.csv").read_text()
    return r


def same(a: dict, b: dict) -> bool:
    """Whether two lock-step runs gave the same metrics and trajectories."""
    return all(a[k] == b[k] for k in COMPARED) and a["trajectories"] == b["trajectories"]


def rtts(r: dict) -> str:
    """Each robot's steady round-trip p50/p99 in ms, from its ``robot_stats`` line."""
    parts = []
    for rid, st in sorted(r["robot_stats"].items(), key=lambda kv: int(kv[0])):
        if st.get("rtt_ms_p50") is None:
            parts.append(f"{rid}: -")
        else:
            parts.append(f"{rid}: {st['rtt_ms_p50']:.0f}/{st['rtt_ms_p99']:.0f}")
    return ", ".join(parts)


def events(r: dict) -> str:
    """The run's membership events, and the robots the launcher told the run's end after it."""
    text = ", ".join(f"{e['event']} {e['robot']} (step {e['step']})" for e in r["events"]) or "none"
    if r.get("ended_after_world"):
        text += f"; still running when the world ended, then exited 0: {r['ended_after_world']}"
    return text


def table(results: dict[str, dict], cases: list[Case]) -> tuple[list[str], bool]:
    """The markdown rows and whether every target was met."""
    rows = ["| run | `fleet up` arguments | completed | same metrics as clean | steps | wall s | overhead | "
            "round trip p50/p99 ms by robot | events | cells lost / published | leftover processes | exits |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    ok = True
    for case in cases:
        r = results[case.name]
        completed = r["reason"] == "coverage"
        exits = sorted({p["exit_code"] for p in r["processes"]})
        base = results.get(case.baseline) if case.baseline else None
        match = "-" if base is None else ("yes" if same(base, r) else "no")
        overhead = "-" if base is None else f"{r['wall_s'] / base['wall_s']:.1f}x"
        ok &= completed and r["cells_lost"] == 0 and not r["leftover"] and exits == [0] and r["exit"] == 0
        if case.name == "lock-step lossy":
            ok &= match == "yes"
        args = " ".join(shlex.quote(a) for a in case.args) or "(clean)"
        rows.append(f"| {case.name} | `{args}` | {'yes' if completed else 'no: ' + r['reason']} | {match} | "
                    f"{r['steps']} | {r['wall_s']:.2f} | {overhead} | {rtts(r)} | {events(r)} | "
                    f"{r['cells_lost']} / {r['published']} | {len(r['leftover'])} | {exits} |")
    return rows, ok


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--map", type=Path, default=ROOM)
    p.add_argument("--out", type=Path, default=None, help="keep the run folders here (default: a temporary folder)")
    p.add_argument("--only", nargs="+", default=None, metavar="NAME", help="run only these cases (their names in "
                   "the table), with the clean runs they are compared with")
    args = p.parse_args()
    wanted = set(args.only or [c.name for c in CASES])
    wanted |= {c.baseline for c in CASES if c.name in wanted and c.baseline}
    cases = [c for c in CASES if c.name in wanted]
    started = datetime.datetime.now(datetime.UTC)
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        results = {}
        for i, case in enumerate(cases):
            results[case.name] = run_case(case, args.map.resolve(), out, i)
            print(f"{case.name}: {results[case.name]['reason']} in {results[case.name]['elapsed_s']:.1f} s",
                  file=sys.stderr, flush=True)
    rows, ok = table(results, cases)
    only = f" --only {shlex.join(args.only)}" if args.only else ""
    link = next(r["link"] for r in results.values() if "link" in r)
    print(f"`python scripts/netem.py{only}` (map `{args.map.name}`), {started:%Y-%m-%d %H:%M} UTC, {machine()}; "
          f"mechanism: {link['mechanism']}\n")
    print("\n".join(rows))
    for name, r in results.items():
        if "link" in r and r["link"]["transport"] == "quic":
            print(f"\n{name}: datagrams dropped by the relays: " + ", ".join(
                f"robot {k}: {v['dropped']} of {v['datagrams']}" for k, v in sorted(r["link"]["relays"].items())))
    print(f"\nAll targets met: {'yes' if ok else 'no'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
