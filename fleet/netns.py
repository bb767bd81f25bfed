"""Kernel link emulation for ``fleet up --link-via netns``: a network namespace per robot, shaped by ``tc``.

Each robot process runs in a namespace of its own (``fleet<PID>r<ID>``, PID the launcher's) joined to the
host's namespace, where the world and the launcher run, by a veth pair: host end ``fl<PID>h<ID>`` at
``10.X.Y.(4k+1)/30``, robot end ``fl<PID>n<ID>`` at ``.(4k+2)``. Every message between a robot and the world
crosses its veth pair, so the kernel's queueing disciplines on both ends shape it: ``netem`` for delay,
jitter and loss (and rate alongside them), ``tbf`` for a rate alone. A partition sets the robot's end down
(connections stay open, as in a real outage) and up again. :meth:`Plane.remove` deletes every namespace and
veth; it runs on every way out of ``fleet up``, and :func:`sweep_stale` removes what a launcher killed by
SIGKILL left behind. Needs root and iproute2 (``ip``, ``tc``).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass

from fleet.link import LinkSpec, _plain

MECHANISM = "network namespaces + veth + tc (fleet.netns)"
NS_RE = re.compile(r"fleet(\d+)r(\d+)")  # a namespace of ours: the launcher's PID, the robot's id
TBF_LATENCY = "500ms"  # how long a packet may wait in tbf's queue (it sets the queue's length)


class NetnsError(RuntimeError):
    """Namespaces, veths or a qdisc could not be made as asked: the run does not start."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    """Run ``ip ARGS`` (or ``tc`` when ``args[0]`` is ``"tc"``); a :class:`NetnsError` quoting it if it fails."""
    cmd = list(args) if args[0] == "tc" else ["ip", *args]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if check and p.returncode != 0:
        raise NetnsError(f"'{' '.join(cmd)}' failed: {p.stderr.strip() or p.stdout.strip()}")
    return p


def needs_netem(spec: LinkSpec | None) -> bool:
    """Whether ``spec`` needs ``netem`` (delay, jitter or loss); a rate alone is ``tbf``'s."""
    return spec is not None and (spec.delay_s > 0 or spec.jitter_s > 0 or spec.loss > 0)


def qdisc(spec: LinkSpec | None) -> list[str]:
    """The ``tc qdisc add ... root`` words that shape one direction as ``spec`` says; ``[]``: none needed."""
    if spec is None:
        return []
    if needs_netem(spec):
        words = ["netem", "delay", f"{round(spec.delay_s * 1e6)}us"]
        if spec.jitter_s:
            words.append(f"{round(spec.jitter_s * 1e6)}us")
        if spec.loss:
            words += ["loss", f"{_plain(spec.loss * 100)}%"]
        if spec.rate_bps:
            words += ["rate", f"{round(spec.rate_bps)}bit"]
        return words
    if spec.rate_bps:
        burst = max(4096, round(spec.rate_bps / 8 / 100))  # 10 ms at the rate, at least a few packets
        return ["tbf", "rate", f"{round(spec.rate_bps)}bit", "burst", str(burst), "latency", TBF_LATENCY]
    return []


def check(spec: LinkSpec | None) -> None:
    """Raise :class:`NetnsError` unless this process can make namespaces and shape links as ``spec`` asks.

    Checked before anything starts: root, ``ip`` and ``tc``, and, for a spec that needs ``netem``, whether
    the kernel has it (a throwaway namespace's loopback is given one), so that a kernel without
    ``sch_netem`` is named with its own answer instead of failing half-way through a launch.
    """
    relay = "use the default userspace relay instead (--link-via relay, or no --link-via)"
    if os.geteuid() != 0:
        raise NetnsError(f"--link-via netns needs root (network namespaces, veth pairs, tc); {relay}, which "
                         f"needs no privileges")
    for tool in ("ip", "tc"):
        if shutil.which(tool) is None:
            raise NetnsError(f"--link-via netns needs '{tool}' (iproute2) on PATH; {relay}, which needs neither")
    if not needs_netem(spec):
        return
    probe = f"flprobe{os.getpid()}"
    try:
        _ip("netns", "add", probe)
        _ip("-n", probe, "link", "set", "lo", "up")
        answer = _ip("tc", "-n", probe, "qdisc", "add", "dev", "lo", "root", *qdisc(spec), check=False)
    finally:
        _ip("netns", "del", probe, check=False)
    if answer.returncode != 0:
        assert spec is not None
        raise NetnsError(f"--link {spec.text()!r} needs the kernel's netem qdisc for delay, jitter and loss, and "
                         f"'tc qdisc add ... {' '.join(qdisc(spec))}' answered: {answer.stderr.strip()!r} "
                         f"(this kernel has no sch_netem; only a rate, which tbf shapes, works with --link-via "
                         f"netns here); {relay}, which emulates delay, jitter and loss itself")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def sweep_stale() -> list[str]:
    """Remove the namespaces (and with them their veths) of launchers that no longer run; their names."""
    listed = _ip("netns", "list", check=False).stdout.split()
    stale = [name for name in listed if (m := NS_RE.fullmatch(name)) and not _alive(int(m.group(1)))]
    for name in stale:
        _ip("netns", "del", name, check=False)
    return stale


def _subnet_octet() -> int:
    """A second octet ``X`` such that no address of this host's namespace is in ``10.X.0.0/16``."""
    used = set(re.findall(r"inet 10\.(\d+)\.", _ip("-o", "-4", "addr", "show", check=False).stdout))
    start = os.getpid() % 128
    for i in range(128):
        x = 128 + (start + i) % 128
        if str(x) not in used:
            return x
    raise NetnsError("no free 10.X.0.0/16 (X 128..255) for the robots' veth links: every one is in use here")


@dataclass(frozen=True)
class RobotLink:
    """One robot's namespace and veth pair: its two ends' names and addresses."""

    robot: int
    namespace: str
    host_dev: str
    robot_dev: str
    host_ip: str
    robot_ip: str


class Plane:
    """The namespaces and veth pairs of one ``fleet up --link-via netns`` run: built, partitioned, removed."""

    def __init__(self, robots: int, spec: LinkSpec | None) -> None:
        if robots > 64 * 256:
            raise NetnsError(f"--link-via netns gives each robot a /30 of one /16: at most {64 * 256} robots")
        self.spec = spec
        self.qdisc = qdisc(spec)
        self.links: list[RobotLink] = []
        self.robots = robots
        self.down: set[int] = set()

    def build(self) -> None:
        """Make every robot's namespace and veth pair, addressed, up and shaped; on any failure, remove them all."""
        pid, x = os.getpid(), _subnet_octet()
        sweep_stale()
        try:
            for u in range(self.robots):
                net, host = f"10.{x}.{u // 64}.", 4 * (u % 64)  # robot u's /30
                link = RobotLink(u, f"fleet{pid}r{u}", f"fl{pid}h{u}", f"fl{pid}n{u}", f"{net}{host + 1}",
                                 f"{net}{host + 2}")
                self.links.append(link)
                self._make(link)
        except BaseException:
            self.remove()
            raise

    def _make(self, link: RobotLink) -> None:
        """One robot's namespace, veth pair, addresses and qdiscs."""
        ns = link.namespace
        _ip("netns", "add", ns)
        _ip("link", "add", link.host_dev, "type", "veth", "peer", "name", link.robot_dev, "netns", ns)
        _ip("addr", "add", f"{link.host_ip}/30", "dev", link.host_dev)
        _ip("-n", ns, "addr", "add", f"{link.robot_ip}/30", "dev", link.robot_dev)
        _ip("link", "set", link.host_dev, "up")
        _ip("-n", ns, "link", "set", link.robot_dev, "up")
        _ip("-n", ns, "link", "set", "lo", "up")
        if self.qdisc:  # both ends: the world's messages to the robot and the robot's to the world
            _ip("tc", "qdisc", "add", "dev", link.host_dev, "root", *self.qdisc)
            _ip("tc", "-n", ns, "qdisc", "add", "dev", link.robot_dev, "root", *self.qdisc)

    def endpoints(self, proto: str, port: int) -> list[str]:
        """The world's listening endpoints: port ``port`` on each veth's host end."""
        return [f"{proto}/{link.host_ip}:{port}" for link in self.links]

    def endpoint(self, robot: int, proto: str, port: int) -> str:
        """The endpoint robot ``robot`` connects to: the world's port across its own veth pair."""
        return f"{proto}/{self.links[robot].host_ip}:{port}"

    def command(self, robot: int, argv: list[str]) -> list[str]:
        """``argv`` run inside robot ``robot``'s namespace (``ip netns exec`` execs it: the PID is the program's)."""
        return ["ip", "netns", "exec", self.links[robot].namespace, *argv]

    def set_up(self, robot: int, up: bool) -> None:
        """Set robot ``robot``'s end of its veth pair up or down (a partition: nothing crosses while down)."""
        link = self.links[robot]
        _ip("-n", link.namespace, "link", "set", link.robot_dev, "up" if up else "down")
        (self.down.discard if up else self.down.add)(robot)

    def stats(self) -> dict[str, dict]:
        """Per robot: its namespace, devices, addresses and what each end's root qdisc sent and dropped."""
        out: dict[str, dict] = {}
        for link in self.links:
            rec: dict = {"namespace": link.namespace, "host_dev": link.host_dev, "robot_dev": link.robot_dev,
                         "host_ip": link.host_ip, "robot_ip": link.robot_ip, "qdisc": " ".join(self.qdisc) or None}
            for end, cmd in (("down", ["tc", "-s", "qdisc", "show", "dev", link.host_dev]),
                             ("up", ["tc", "-n", link.namespace, "-s", "qdisc", "show", "dev", link.robot_dev])):
                text = _ip(*cmd, check=False).stdout
                if m := re.search(r"Sent (\d+) bytes (\d+) pkt \(dropped (\d+)", text):
                    rec[f"bytes_{end}"], rec[f"packets_{end}"], rec[f"dropped_{end}"] = map(int, m.groups())
            out[str(link.robot)] = rec
        return out

    def remove(self) -> None:
        """Delete every namespace and host-side veth end of this run (deleting one end deletes the pair)."""
        with _signals_held():
            for link in self.links:
                _ip("link", "del", link.host_dev, check=False)
                _ip("netns", "del", link.namespace, check=False)
            self.links = []


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """Hold SIGINT and SIGTERM (a second Ctrl-C) until the block ends, so that clean-up is never cut short."""
    held = {signal.SIGINT, signal.SIGTERM}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def leftovers(pid: int) -> list[str]:
    """Namespaces and links named after launcher ``pid`` that still exist: none once its run has ended."""
    names = [n for n in _ip("netns", "list", check=False).stdout.split() if n.startswith(f"fleet{pid}r")]
    devs = re.findall(rf"\d+: (fl{pid}[hn]\d+)[@:]", _ip("-o", "link", "show", check=False).stdout)
    return names + devs
