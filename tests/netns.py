"""Two network namespaces joined by a veth pair, made and removed by the test that needs them."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from collections.abc import Iterator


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
