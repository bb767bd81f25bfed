"""Two network namespaces joined by a veth pair, made and removed by the test that needs them."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

from .conftest import FLEET, STARTS


def netns_available() -> str:
    """Why network namespaces cannot be made here, or ``""`` when they can."""
    if sys.platform != "linux" or os.geteuid() != 0:
        return "network namespaces need root on Linux"
    probe = subprocess.run(["ip", "netns", "add", f"fleetprobe{os.getpid()}"], capture_output=True, text=True)
    if probe.returncode != 0:
        return f"'ip netns add' is not permitted here: {probe.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", f"fleetprobe{os.getpid()}"], capture_output=True)
    return ""


def sh(*cmd: str) -> None:
    subprocess.run(cmd, check=True, capture_output=True, text=True)


@contextlib.contextmanager
def two_hosts(tag: str, subnet: str, procs: list[subprocess.Popen]) -> Iterator[tuple[str, str]]:
    """Namespaces ``(a, b)`` at ``subnet``.1 and ``subnet``.2 (e.g. ``10.211.0``), joined by a veth pair.

    On the way out every process in ``procs`` still running is killed, then both namespaces go.
    """
    pid = os.getpid()
    a, b = f"{tag}A{pid}", f"{tag}B{pid}"
    va, vb = f"v{tag[:3]}a{pid % 100000}", f"v{tag[:3]}b{pid % 100000}"
    try:
        sh("ip", "netns", "add", a)
        sh("ip", "netns", "add", b)
        sh("ip", "link", "add", va, "type", "veth", "peer", "name", vb)
        sh("ip", "link", "set", va, "netns", a)
        sh("ip", "link", "set", vb, "netns", b)
        for ns, dev, host in ((a, va, 1), (b, vb, 2)):
            sh("ip", "-n", ns, "addr", "add", f"{subnet}.{host}/24", "dev", dev)
            sh("ip", "-n", ns, "link", "set", dev, "up")
            sh("ip", "-n", ns, "link", "set", "lo", "up")
        yield a, b
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        subprocess.run(["ip", "netns", "del", a], capture_output=True)
        subprocess.run(["ip", "netns", "del", b], capture_output=True)


def run_across(a: str, b: str, subnet: str, room_yaml: Path, out: Path, procs: list[subprocess.Popen]) -> dict:
    """A lock-step run with the world in ``a`` and both robots in ``b``; the world's metrics."""
    ep = f"tcp/{subnet}.1:7447"
    world = subprocess.Popen(["ip", "netns", "exec", a, *FLEET, "world", "--run", "nl", "--listen", ep,
                              "--map", str(room_yaml), "--robots", "2", "--starts", *STARTS, "--out", str(out),
                              "--no-plot"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    procs.append(world)
    for u in range(2):
        procs.append(subprocess.Popen(["ip", "netns", "exec", b, *FLEET, "robot", "--run", "nl", "--connect", ep,
                                       "--robot", str(u)], stdout=subprocess.PIPE, stderr=subprocess.PIPE))
    _, err = world.communicate(timeout=300)
    assert world.returncode == 0, err
    for p in procs[1:]:
        assert p.wait(timeout=60) == 0
    return json.loads((out / "metrics.json").read_text())
