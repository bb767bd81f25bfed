"""A userspace link emulator: a relay between two Zenoh endpoints that delays, jitters, rate-limits, stalls and cuts.

This kernel has no ``sch_netem``, so ``fleet up --link`` puts one relay process per robot between the robot and
the world: the world listens on ``P``, the relay on ``P2`` and forwards to ``P``, the robot connects to ``P2``.

- **TCP** (``tcp/`` endpoints): every chunk read from one side is written to the other after ``delay`` plus a
  uniform ``jitter`` draw, no earlier than the chunk before it (a TCP stream cannot reorder), and after its
  serialization time at ``rate``. Loss cannot be emulated here: TCP would retransmit and show it as delay.
- **UDP** (``udp/`` or ``quic/`` endpoints, QUIC being UDP datagrams): every datagram is dropped with
  probability ``loss``, else sent after ``delay`` plus jitter (datagrams may reorder) and its
  serialization time; a full queue drops at its tail.
- **Partitions**: SIGUSR1 stalls the link (nothing is delivered in either direction, TCP connections stay
  open and fill up, as in a real partition shorter than TCP's timeouts; UDP datagrams are dropped) or, with
  ``--cut``, closes every connection and refuses new ones; SIGUSR2 heals it.

Delays and drops come from one seeded generator per direction of each connection (or peer), so a seed gives
the same sequence of draws; over TCP, which bytes each draw applies to depends on how the kernel chunks the
stream. On SIGTERM or SIGINT the relay prints one ``{"link_stats": ...}`` JSON line and exits 0.

    python -m fleet.link --listen tcp/127.0.0.1:7448 --to tcp/127.0.0.1:7447 --spec "delay 50ms jitter 10ms"
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import json
import logging
import random
import re
import signal
import sys
import time
from dataclasses import asdict, dataclass, field
from decimal import Decimal

from fleet.options import add_options, nonnegative_int, opt, settings_from

log = logging.getLogger(__name__)

MECHANISM = "userspace relay (fleet.link)"
CHUNK = 64 * 1024
QUEUE_BYTES = 4 * 1024 * 1024  # per direction: a TCP reader stops reading beyond it, a UDP queue drops
_TIME = {"us": "1e-6", "ms": "1e-3", "s": "1"}  # decimal: 800us is exactly the double nearest 0.0008
_RATE = {"bit": "1", "kbit": "1e3", "mbit": "1e6", "gbit": "1e9"}
GRAMMAR = "delay TIME [jitter TIME] [loss PERCENT%] [rate RATE], TIME like 50ms, 2s or 800us, RATE like 1mbit"


@dataclass(frozen=True)
class LinkSpec:
    """One direction's impairments (both directions get the same): seconds, a fraction, bits per second."""

    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0
    rate_bps: float = 0.0  # 0: unlimited

    @staticmethod
    def parse(text: str) -> LinkSpec:
        """``"delay 50ms jitter 10ms loss 5% rate 1mbit"`` (any order, each at most once, every part optional)."""
        words = text.split()
        if not words or len(words) % 2:
            raise ValueError(f"--link expects '{GRAMMAR}', got {text!r}")
        seen: dict[str, float] = {}
        for name, value in zip(words[::2], words[1::2], strict=True):
            if name in seen:
                raise ValueError(f"--link gives {name!r} twice in {text!r}")
            if name in ("delay", "jitter"):
                seen[name] = _number(value, _TIME, name, "a time such as 50ms, 2s or 800us")
            elif name == "loss":
                if not value.endswith("%"):
                    raise ValueError(f"--link loss must be a percentage such as 5%, got {value!r}")
                seen[name] = _number(value[:-1], {"": "1"}, name, "a percentage such as 5%") / 100.0
                if seen[name] > 1.0:
                    raise ValueError(f"--link loss must be at most 100%, got {value!r}")
            elif name == "rate":
                seen[name] = _number(value, _RATE, name, "a rate such as 1mbit, 500kbit or 2gbit")
                if seen[name] == 0:
                    raise ValueError("--link rate must be above 0")
            else:
                raise ValueError(f"--link: unknown impairment {name!r}; expected '{GRAMMAR}'")
        spec = LinkSpec(seen.get("delay", 0.0), seen.get("jitter", 0.0), seen.get("loss", 0.0), seen.get("rate", 0.0))
        if spec.jitter_s > spec.delay_s:
            raise ValueError(f"--link jitter ({value_text(spec.jitter_s)}) must not exceed delay "
                             f"({value_text(spec.delay_s)}): a packet cannot arrive before it was sent")
        return spec

    @property
    def transport(self) -> str:
        """The Zenoh link a fleet uses under this spec: ``quic`` when it drops packets, else ``tcp``.

        Loss needs datagrams (TCP would hide it as delay), and Zenoh's own ``udp`` link does not retransmit:
        a lost declaration (a subscriber, a liveliness token) is never sent again, so a robot may never come
        up. QUIC runs over UDP datagrams, which the relay drops, and retransmits what was lost.
        """
        return "quic" if self.loss > 0 else "tcp"

    def text(self) -> str:
        """The spec in the grammar :meth:`parse` reads."""
        parts = [f"delay {value_text(self.delay_s)}"]
        if self.jitter_s:
            parts.append(f"jitter {value_text(self.jitter_s)}")
        if self.loss:
            parts.append(f"loss {_plain(self.loss * 100)}%")
        if self.rate_bps:
            parts.append(f"rate {_plain(self.rate_bps)}bit")
        return " ".join(parts)


def _number(value: str, units: dict[str, str], name: str, what: str) -> float:
    """``value`` (a non-negative number and one of ``units``) in base units, or a ValueError naming ``what``."""
    match = re.fullmatch(r"(\d+(?:\.\d*)?|\.\d+)([a-z]*)", value.lower())
    if match is None or match.group(2) not in units:
        raise ValueError(f"--link {name} must be {what}, got {value!r}")
    return float(Decimal(match.group(1)) * Decimal(units[match.group(2)]))


def _plain(x: float) -> str:
    """A number without an exponent (the grammar has none): ``1e-05`` as ``0.00001``."""
    return format(Decimal(repr(x)).normalize(), "f")


def value_text(seconds: float) -> str:
    """Seconds as the grammar writes them (``50ms``)."""
    return f"{_plain(float(Decimal(repr(seconds)) * 1000))}ms"


@dataclass(frozen=True)
class Partition:
    """Stall (or, with ``cut``, cut) robot ``robot``'s link ``start_s`` seconds into the run for ``seconds``."""

    robot: int
    start_s: float
    seconds: float
    cut: bool = False

    @staticmethod
    def parse(text: str) -> Partition:
        """``"1@5:2"``: robot 1's link, from 5 s into the run, for 2 s; ``"1@5:2:cut"`` closes its connections."""
        match = re.fullmatch(r"(\d+)@(\d+(?:\.\d*)?)s?:(\d+(?:\.\d*)?)s?(:cut)?", text.strip())
        if match is None:
            raise ValueError(f"--partition expects ID@WHEN:SECONDS[:cut] (e.g. 1@5:2: robot 1's link is stalled "
                             f"5 s into the run, for 2 s), got {text!r}")
        part = Partition(int(match.group(1)), float(match.group(2)), float(match.group(3)), bool(match.group(4)))
        if part.seconds <= 0:
            raise ValueError(f"--partition must last more than 0 s, got {text!r}")
        return part


# ----------------------------------------------------------------------------- the relay

@dataclass
class Stats:
    """What the relay did, printed at exit."""

    connections: int = 0
    refused: int = 0  # connections closed at once while the link was cut
    bytes_up: int = 0  # towards the ``--to`` endpoint
    bytes_down: int = 0
    datagrams: int = 0
    dropped: int = 0  # UDP datagrams dropped for loss, a stall or a full queue
    stalls: list[float] = field(default_factory=list)  # seconds each stall or cut lasted
    max_queue_bytes: int = 0


class Clock:
    """When each chunk of one direction arrives: serialization at ``rate``, then delay and jitter, seeded."""

    def __init__(self, spec: LinkSpec, seed: int, ordered: bool) -> None:
        self.spec, self.rng, self.ordered = spec, random.Random(seed), ordered
        self.free_at = 0.0  # when the emulated wire is free again
        self.last = 0.0

    def due(self, now: float, size: int) -> float:
        """The delivery time of ``size`` bytes handed over at ``now`` (monotonic seconds)."""
        s = self.spec
        sent = max(now, self.free_at) + (size * 8 / s.rate_bps if s.rate_bps else 0.0)
        self.free_at = sent
        at = sent + s.delay_s + (self.rng.uniform(-s.jitter_s, s.jitter_s) if s.jitter_s else 0.0)
        if self.ordered:
            at = max(at, self.last)
        self.last = at
        return at

    def drop(self) -> bool:
        """Whether the next datagram is lost."""
        return self.spec.loss > 0 and self.rng.random() < self.spec.loss


def _host_port(endpoint: str) -> tuple[str, str, int]:
    """``tcp/127.0.0.1:7447`` as ``("tcp", "127.0.0.1", 7447)``."""
    match = re.fullmatch(r"(tcp|udp|quic)/(.+):(\d+)", endpoint)
    if match is None:
        raise ValueError(f"a relay endpoint looks like tcp/HOST:PORT, udp/HOST:PORT or quic/HOST:PORT, "
                         f"got {endpoint!r}")
    return match.group(1), match.group(2), int(match.group(3))


class Relay:
    """Forwards ``listen`` to ``to`` with ``spec``'s impairments; :meth:`stall`, :meth:`cut` and :meth:`heal`."""

    def __init__(self, listen: str, to: str, spec: LinkSpec, seed: int = 0) -> None:
        self.proto, self.host, self.port = _host_port(listen)
        to_proto, self.to_host, self.to_port = _host_port(to)
        if to_proto != self.proto:
            raise ValueError(f"the relay cannot turn {self.proto} into {to_proto}")
        if self.proto == "quic":  # QUIC is UDP datagrams: relayed, and dropped, as such
            self.proto = "udp"
        if self.proto == "tcp" and spec.loss:
            raise ValueError("a TCP relay cannot drop packets (TCP retransmits them): use udp/ endpoints for loss")
        self.spec, self.seed = spec, seed
        self.stats = Stats()
        self.stalled = False
        self.is_cut = False
        self.stalled_since = 0.0
        self.healed = asyncio.Event()
        self.healed.set()
        self.conns: list[asyncio.StreamWriter] = []
        self.streams = 0  # draws: one seeded generator per direction of each connection or peer
        self.server: asyncio.AbstractServer | None = None
        self.udp: asyncio.DatagramTransport | None = None
        self.front: _UdpFront | None = None

    def _clock(self, ordered: bool) -> Clock:
        self.streams += 1
        return Clock(self.spec, self.seed * 1_000_003 + self.streams, ordered)

    async def start(self) -> None:
        """Listen (TCP server or UDP socket)."""
        loop = asyncio.get_running_loop()
        if self.proto == "tcp":
            self.server = await asyncio.start_server(self._tcp_client, self.host, self.port, reuse_address=True)
        else:
            self.front = _UdpFront(self)
            self.udp, _ = await loop.create_datagram_endpoint(lambda: self.front, local_addr=(self.host, self.port))

    def stall(self) -> None:
        """Deliver nothing, in either direction, until :meth:`heal`."""
        if not self.stalled:
            self.stalled, self.stalled_since = True, time.monotonic()
            self.healed.clear()

    def cut(self) -> None:
        """Close every connection and refuse new ones until :meth:`heal` (UDP: a stall)."""
        self.stall()
        self.is_cut = True
        for w in self.conns:
            w.transport.abort()

    def heal(self) -> None:
        """End a stall or cut: held data flows again."""
        if self.stalled:
            self.stats.stalls.append(round(time.monotonic() - self.stalled_since, 3))
        self.stalled = self.is_cut = False
        self.healed.set()

    async def close(self) -> None:
        """Stop listening and close every connection."""
        if self.server is not None:
            self.server.close()
        if self.udp is not None:
            self.udp.close()
        for peer in self.front.peers.values() if self.front is not None else ():
            if peer.transport is not None:
                peer.transport.close()
        for w in self.conns:
            w.transport.abort()

    # -- TCP

    async def _tcp_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self.is_cut:
            self.stats.refused += 1
            writer.transport.abort()
            return
        try:
            up_reader, up_writer = await asyncio.open_connection(self.to_host, self.to_port)
        except OSError:
            writer.transport.abort()
            return
        self.stats.connections += 1
        self.conns += [writer, up_writer]
        await asyncio.gather(self._pipe(reader, up_writer, self._clock(True), "bytes_up"),
                             self._pipe(up_reader, writer, self._clock(True), "bytes_down"),
                             return_exceptions=True)
        for w in (writer, up_writer):
            w.transport.abort()
            self.conns.remove(w)

    async def _pipe(self, src: asyncio.StreamReader, dst: asyncio.StreamWriter, clock: Clock, counter: str) -> None:
        """Copy one direction through ``clock``; reading stops while :data:`QUEUE_BYTES` are held."""
        queue: collections.deque[tuple[float, bytes]] = collections.deque()
        held = 0
        more = asyncio.Event()
        room = asyncio.Event()
        room.set()
        done = False

        async def read() -> None:
            nonlocal held, done
            try:
                while chunk := await src.read(CHUNK):
                    await room.wait()
                    queue.append((clock.due(time.monotonic(), len(chunk)), chunk))
                    held += len(chunk)
                    self.stats.max_queue_bytes = max(self.stats.max_queue_bytes, held)
                    if held >= QUEUE_BYTES:
                        room.clear()
                    more.set()
            finally:
                done = True
                more.set()

        async def write() -> None:
            nonlocal held
            while True:
                if not queue:
                    if done:
                        return
                    more.clear()
                    await more.wait()
                    continue
                await self.healed.wait()
                at, chunk = queue[0]
                wait = at - time.monotonic()
                if wait > 0:
                    await asyncio.sleep(wait)
                    continue  # a stall may have begun meanwhile
                queue.popleft()
                held -= len(chunk)
                if held < QUEUE_BYTES:
                    room.set()
                dst.write(chunk)
                setattr(self.stats, counter, getattr(self.stats, counter) + len(chunk))
                await dst.drain()

        reader = asyncio.ensure_future(read())
        try:
            await write()
        finally:
            reader.cancel()
            with contextlib.suppress(asyncio.CancelledError, OSError):
                await reader
            dst.transport.abort()

    # -- UDP

    def send_later(self, clock: Clock, queue: list[int], data: bytes, send) -> None:
        """Drop ``data`` (loss, stall, full queue) or send it when ``clock`` says."""
        self.stats.datagrams += 1
        if clock.drop() or self.stalled or queue[0] + len(data) > QUEUE_BYTES:
            self.stats.dropped += 1
            return
        loop = asyncio.get_running_loop()
        queue[0] += len(data)
        self.stats.max_queue_bytes = max(self.stats.max_queue_bytes, queue[0])
        delay = clock.due(time.monotonic(), len(data)) - time.monotonic()

        def deliver() -> None:
            queue[0] -= len(data)
            if self.stalled:  # a stall that began while it was on the way: lost
                self.stats.dropped += 1
                return
            send(data)

        loop.call_later(max(delay, 0.0), deliver)


class _UdpFront(asyncio.DatagramProtocol):
    """The relay's listening socket: one upstream socket (and clock pair) per client address."""

    def __init__(self, relay: Relay) -> None:
        self.relay = relay
        self.peers: dict[tuple, _UdpPeer] = {}
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        peer = self.peers.get(addr)
        if peer is None:
            peer = self.peers[addr] = _UdpPeer(self, addr)
            self.relay.stats.connections += 1
            asyncio.ensure_future(peer.open())
        peer.up(data)


class _UdpPeer(asyncio.DatagramProtocol):
    """One client of the UDP relay: its socket towards ``--to``."""

    def __init__(self, front: _UdpFront, addr: tuple) -> None:
        self.front, self.addr, self.relay = front, addr, front.relay
        self.up_clock, self.down_clock = self.relay._clock(False), self.relay._clock(False)
        self.up_queue, self.down_queue = [0], [0]
        self.transport: asyncio.DatagramTransport | None = None
        self.pending: list[bytes] = []

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        await loop.create_datagram_endpoint(lambda: self, remote_addr=(self.relay.to_host, self.relay.to_port))

    def connection_made(self, transport) -> None:
        self.transport = transport
        for data in self.pending:
            transport.sendto(data)
        self.pending.clear()

    def _send_up(self, data: bytes) -> None:
        if self.transport is None:
            self.pending.append(data)
        else:
            self.transport.sendto(data)
            self.relay.stats.bytes_up += len(data)

    def _send_down(self, data: bytes) -> None:
        if self.front.transport is not None:
            self.front.transport.sendto(data, self.addr)
            self.relay.stats.bytes_down += len(data)

    def up(self, data: bytes) -> None:
        self.relay.send_later(self.up_clock, self.up_queue, data, self._send_up)

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        self.relay.send_later(self.down_clock, self.down_queue, data, self._send_down)

    def error_received(self, exc: Exception) -> None:
        """The world's port refused (it is restarting): the datagram is lost, as on a real network."""
        self.relay.stats.dropped += 1


# ----------------------------------------------------------------------------- the process

async def serve(listen: str, to: str, spec: LinkSpec, seed: int, cut: bool) -> Stats:
    """Run a relay until SIGTERM or SIGINT; SIGUSR1 stalls (``cut``: cuts) the link, SIGUSR2 heals it."""
    relay = Relay(listen, to, spec, seed)
    await relay.start()
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    loop.add_signal_handler(signal.SIGUSR1, relay.cut if cut else relay.stall)
    loop.add_signal_handler(signal.SIGUSR2, relay.heal)
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    log.info(f"link: {listen} -> {to}: {spec.text()} ({relay.proto}, seed {seed})")
    await stop.wait()
    await relay.close()
    return relay.stats


@dataclass
class LinkSettings:
    """A relay process's options (``python -m fleet.link``; the launcher writes them, one relay per robot)."""

    listen: str = field(default="", metadata=opt("the endpoint the relay listens on, e.g. tcp/127.0.0.1:7448",
                                                 required=True))
    to: str = field(default="", metadata=opt("the endpoint it forwards to, e.g. tcp/127.0.0.1:7447", required=True))
    spec: str = field(default="delay 0ms", metadata=opt(GRAMMAR.replace("%", "%%")))  # argparse formats help with %
    seed: int = field(default=0, metadata=opt(None, type=nonnegative_int))
    cut: bool = field(default=False, metadata=opt("SIGUSR1 closes connections instead of stalling them"))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_options(p, LinkSettings)
    s = settings_from(LinkSettings, p.parse_args(argv))
    try:
        spec = LinkSpec.parse(s.spec)
        stats = asyncio.run(serve(s.listen, s.to, spec, s.seed, s.cut))
    except ValueError as exc:
        log.error(f"link: error: {exc}")
        return 2
    print(json.dumps({"link_stats": asdict(stats)}), flush=True)
    return 0


if __name__ == "__main__":
    from fleet.options import setup_logging

    setup_logging()
    sys.exit(main())
