"""Fuzz a running lock-step fleet with malformed traffic on every key, and check nothing changed.

Runs the paper's setting once in process (the reference), then as a fleet while a
fuzzer process publishes every kind of bad message of :mod:`fleet.fuzzing` on every
key of the run (sniffing real actions to replay, reorder and forge them). Prints the
messages sent by kind, how many the processes rejected, crashed processes (must be
0) and whether the exploration result is identical to the clean one.

    python scripts/fuzz_fleet.py [--rounds-per-s 50]
"""

from __future__ import annotations

import argparse
import collections
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from fleet import fuzzing
from fleet import messages as m
from fleet.transport import Node, free_port, make_config

ROOM = Path(__file__).resolve().parents[2] / "shared" / "maps" / "explore-bench" / "room.yaml"
STARTS = ["--starts", "60,60", "150,150"]
COMPARED = ("coverage", "d90", "d98", "overlap", "steps", "distance", "decisions")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds-per-s", type=float, default=50.0)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        clean = subprocess.run([sys.executable, "-m", "fleet.cli", "explore", "--map", str(ROOM), *STARTS, "--json",
                                "--no-plot", "--out", str(out / "clean")], capture_output=True, text=True, check=True)
        ref = json.loads(clean.stdout.strip().splitlines()[-1])
        run, ep = "fuzz", f"tcp/127.0.0.1:{free_port()}"
        fleet = subprocess.Popen([sys.executable, "-m", "fleet.cli", "up", "--map", str(ROOM), *STARTS, "--run", run,
                                  "--listen", ep, "--out", str(out / "fuzz"), "--json", "--no-plot", "--quiet"],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        sent: collections.Counter[str] = collections.Counter()
        rng = np.random.default_rng(args.seed)
        sniffed: collections.deque[tuple[str, bytes]] = collections.deque(maxlen=4)
        with Node(make_config("client", connect=[ep])) as node:
            node.subscribe(m.key(run, "robot", "*", "action"), "sniff")
            while fleet.poll() is None:
                while (item := node.inbox.get(timeout=0)) is not None:
                    sniffed.append((item.key, item.payload))
                for kind, key, payload in fuzzing.payloads(run, 2, (250, 250), rng, list(sniffed)):
                    node.put_raw(key, payload)
                    sent[kind] += 1
                time.sleep(1.0 / args.rounds_per_s)
        stdout, stderr = fleet.communicate()
        if fleet.returncode != 0:
            print(stderr[-3000:], file=sys.stderr)
        r = json.loads(stdout.strip().splitlines()[-1])
        robot_rejected = 0
        for log in (out / "fuzz" / "logs").glob("robot-*.log"):
            for line in log.read_text().splitlines():
                if line.startswith('{"robot_stats"'):
                    robot_rejected += json.loads(line)["robot_stats"]["rejected"]
        crashes = sum(1 for proc in r["processes"] if proc["exit_code"] != 0)
        same = all(ref[k] == r[k] for k in COMPARED) and \
            (out / "clean" / "trajectories.csv").read_text() == (out / "fuzz" / "trajectories.csv").read_text()
    print(f"messages sent: {sum(sent.values())} ({', '.join(f'{k} {v}' for k, v in sorted(sent.items()))})")
    print(f"rejected: world {r['rejected_total']} ({r['rejected']}), robots {robot_rejected}")
    print(f"crashes: {crashes}; exit code {fleet.returncode}")
    print(f"result identical to the clean run: {same} (D98 {r['d98']:.1f} vs {ref['d98']:.1f}, "
          f"S_o {r['overlap']:.4f} vs {ref['overlap']:.4f})")


if __name__ == "__main__":
    main()
