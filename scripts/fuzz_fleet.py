"""Fuzz running fleets with malformed traffic on every key, and check nothing changed.

Runs the paper's setting once in process (the reference), then as lock-step fleets while a
fuzzer publishes every kind of bad message of :mod:`fleet.testing.fuzzing` on every key of the run
(sniffing real actions to replay, reorder and forge them), run after run until ``--messages``
have been sent. Each run's exploration result must be identical to the clean one and every
process must exit 0. ``--training-messages`` then does the same to short distributed training
runs (every training key, :func:`fleet.testing.fuzzing.training_payloads`): every episode must be
recorded, nothing bad may reach the replay buffer, and every process must exit 0. Prints the
messages sent by kind, the rate, how many the processes rejected, and crashes (must be 0).

    python scripts/fuzz_fleet.py [--messages 1000000] [--training-messages 300000] [--rounds-per-s 0]
"""

from __future__ import annotations

import argparse
import collections
import csv
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from fleet import messages as m
from fleet.testing import fuzzing
from fleet.transport import Node, free_port, make_config

ROOM = Path(__file__).resolve().parents[2] / "shared" / "maps" / "explore-bench" / "room.yaml"
STARTS = ["--starts", "60,60", "150,150"]
COMPARED = ("coverage", "d90", "d98", "overlap", "steps", "distance", "decisions")
FLEET = [sys.executable, "-m", "fleet.cli"]
EPISODES = 6


def pace(rounds_per_s: float) -> None:
    """Sleep between rounds (``0``: none, as fast as the fuzzer can publish)."""
    if rounds_per_s > 0:
        time.sleep(1.0 / rounds_per_s)


def fuzz_fleet_run(out: Path, ref: dict, rng: np.random.Generator, rounds_per_s: float,
                   sent: collections.Counter[str]) -> dict:
    """One fuzzed lock-step run: identical to ``ref``, its rejections and crashes."""
    run, ep = "fuzz", f"tcp/127.0.0.1:{free_port()}"
    fleet = subprocess.Popen([*FLEET, "up", "--map", str(ROOM), *STARTS, "--run", run, "--listen", ep,
                              "--out", str(out), "--json", "--no-plot", "--quiet"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sniffed: collections.deque[tuple[str, bytes]] = collections.deque(maxlen=4)
    first = True
    with Node(make_config("client", connect=[ep])) as node:
        node.subscribe(m.key(run, "robot", "*", "action"), "sniff")
        while fleet.poll() is None:
            while (item := node.inbox.get(timeout=0)) is not None:
                sniffed.append((item.key, item.payload))
            for kind, key, payload in fuzzing.payloads(run, 2, (250, 250), rng, list(sniffed), huge=first):
                node.put_raw(key, payload)
                sent[kind] += 1
            first = False
            pace(rounds_per_s)
    stdout, stderr = fleet.communicate()
    if fleet.returncode != 0:
        print(stderr[-3000:], file=sys.stderr)
        return {"same": False, "crashes": 1, "world_rejected": 0, "robot_rejected": 0}
    r = json.loads(stdout.strip().splitlines()[-1])
    robot_rejected = 0
    for log in (out / "logs").glob("robot-*.log"):
        for line in log.read_text().splitlines():
            if line.startswith('{"robot_stats"'):
                robot_rejected += json.loads(line)["robot_stats"]["rejected"]
    same = all(ref[k] == r[k] for k in COMPARED) and \
        (out.parent / "clean" / "trajectories.csv").read_text() == (out / "trajectories.csv").read_text()
    return {"same": same, "crashes": sum(1 for p in r["processes"] if p["exit_code"] != 0),
            "world_rejected": r["rejected_total"], "robot_rejected": robot_rejected}


def fuzz_training_run(out: Path, rng: np.random.Generator, rounds_per_s: float,
                      sent: collections.Counter[str]) -> dict:
    """One fuzzed distributed training run (one arena, two robots): complete, clean buffer, its rejections."""
    run, ep = "fz", f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([*FLEET, "train", "--distributed", "--arenas", "1", "--listen", ep, "--map", str(ROOM),
                             *STARTS, "--run", run, "--max-steps", "10", "--episodes", str(EPISODES),
                             "--eval-every", "3", "--out", str(out), "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sniffed: collections.deque[tuple[str, bytes]] = collections.deque(maxlen=3)
    with Node(make_config("client", connect=[ep])) as node:
        node.subscribe(m.key(run, "train", "transition", "*"), "sniff")
        while proc.poll() is None:
            while (item := node.inbox.get(timeout=0)) is not None:
                sniffed.append((item.key, item.payload))
            for kind, key, payload in fuzzing.training_payloads(run, [0], 2, rng, list(sniffed)):
                node.put_raw(key, payload)
                sent[kind] += 1
            pace(rounds_per_s)
    _, err = proc.communicate()
    if proc.returncode != 0:
        print(err[-3000:], file=sys.stderr)
        return {"ok": False, "crashes": 1, "rejected": 0}
    with (out / "train.csv").open() as f:
        episodes = [int(r["episode"]) for r in csv.DictReader(f) if r.get("wall_s")]
    s = json.loads((out / "trainer.json").read_text())
    robots = [json.loads((out / "logs" / f"arena0-robot{u}.log").read_text().strip().splitlines()[-1])
              for u in range(2)]
    ok = episodes == list(range(1, EPISODES + 1)) and s["updates"] == int((s["transitions"] - 49) * 0.25 + 1e-9)
    return {"ok": ok, "crashes": sum(1 for p in s["arena_processes"] if p["exit_code"] != 0),
            "rejected": s["rejected"] + sum(r["rejected"] for r in robots)}


def report(what: str, sent: collections.Counter[str], wall: float, runs: list[dict]) -> None:
    total = sum(sent.values())
    print(f"{what}: {len(runs)} runs, {total} messages in {wall:.0f} s ({total / max(wall, 1e-9):.0f} msg/s): "
          f"{', '.join(f'{k} {v}' for k, v in sorted(sent.items()))}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--messages", type=int, default=1, help="fuzz lock-step runs until this many messages are sent")
    p.add_argument("--training-messages", type=int, default=0, help="then fuzz training runs until this many")
    p.add_argument("--rounds-per-s", type=float, default=50.0, help="rounds of bad messages a second (0: no pause)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    rng = np.random.default_rng(args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        clean = subprocess.run([*FLEET, "explore", "--map", str(ROOM), *STARTS, "--json", "--no-plot",
                                "--out", str(out / "clean")], capture_output=True, text=True, check=True)
        ref = json.loads(clean.stdout.strip().splitlines()[-1])
        sent: collections.Counter[str] = collections.Counter()
        runs: list[dict] = []
        t0 = time.monotonic()
        while sum(sent.values()) < args.messages:
            runs.append(fuzz_fleet_run(out / f"fuzz{len(runs)}", ref, rng, args.rounds_per_s, sent))
            print(f"  fleet run {len(runs)}: {sum(sent.values())} sent so far, {runs[-1]}", flush=True)
        report("lock-step fleets", sent, time.monotonic() - t0, runs)
        print(f"rejected: world {sum(r['world_rejected'] for r in runs)}, "
              f"robots {sum(r['robot_rejected'] for r in runs)}")
        print(f"crashes: {sum(r['crashes'] for r in runs)}; "
              f"every result identical to the clean run: {all(r['same'] for r in runs)} "
              f"(D98 {ref['d98']:.1f}, S_o {ref['overlap']:.4f})")
        tsent: collections.Counter[str] = collections.Counter()
        truns: list[dict] = []
        t0 = time.monotonic()
        while sum(tsent.values()) < args.training_messages:
            truns.append(fuzz_training_run(out / f"train{len(truns)}", rng, args.rounds_per_s, tsent))
            print(f"  training run {len(truns)}: {sum(tsent.values())} sent so far, {truns[-1]}", flush=True)
        if truns:
            report("distributed training", tsent, time.monotonic() - t0, truns)
            print(f"rejected: {sum(r['rejected'] for r in truns)}; crashes: {sum(r['crashes'] for r in truns)}; "
                  f"every run complete with a clean buffer: {all(r['ok'] for r in truns)}")
        print(f"total messages: {sum(sent.values()) + sum(tsent.values())}")


if __name__ == "__main__":
    main()
