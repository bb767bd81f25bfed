"""Zenoh session set-up and a small inbox, the only Zenoh plumbing the fleet needs.

Sessions are opened explicitly, with multicast scouting off and explicit
endpoints, so a fleet on one host talks over loopback only and a multi-host fleet
only where it is told to. Subscriptions feed one thread-safe :class:`Inbox` per
process: Zenoh's callback only enqueues raw bytes, and the process decodes and
validates them in its own loop, so a bad message can never break the session.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import queue
import socket
import threading
import traceback
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import zenoh

from fleet import messages
from fleet.security import Security, from_env

DEFAULT_PORT = 7447
# Zenoh's async runtimes with one worker thread each. In practice this drops the second receiving
# thread Zenoh starts in every process: a fleet runs many processes on few cores, and the extra
# thread only adds wake-ups. Read when the first session opens; a ZENOH_RUNTIME already set wins.
LEAN_RUNTIME = "(" + ",".join(f"{r}:(worker_threads:1)" for r in ("app", "acc", "tx", "rx", "net")) + ")"
# How long a silent link lives (Zenoh's lease) and how many keep-alives each lease carries. A robot whose
# link is stalled or cut for longer loses its session and, with it, its liveliness token: the world takes it
# out of the run (a lock-step world waits for it this long at most) and it rejoins when the link heals.
# Zenoh's default is a 10 s lease; docs/reference.md ("Lossy and partitioned links") says why this one.
LEASE_S = 3.0
# The lease of a fleet behind lossy links (fleet up --link with loss): QUIC's retransmission backoff can hold a
# link's traffic past 3 s (measured in docs/reference.md, "Lossy and partitioned links"), which would take a
# robot out of the run that was never cut off.
LOSSY_LEASE_S = 10.0
LINK_TLS_ENV = "FLEET_LINK_TLS"  # a security file whose TLS files quic/ links use (fleet up makes one for lossy links)
KEEP_ALIVES = 4


def make_config(mode: str = "client", listen: Iterable[str] = (), connect: Iterable[str] = (),
                connect_timeout_s: float = 30.0, security: Security | None = None,
                link_tls: str | None = None, lease_s: float | None = None) -> zenoh.Config:
    """A Zenoh config: ``mode`` router/peer/client, explicit endpoints, no multicast scouting.

    Connecting retries for ``connect_timeout_s`` seconds, so processes may start in any order.
    ``security`` (default: the file ``FLEET_SECURITY`` names, if set) adds TLS and
    user/password authentication, and turns ``tcp/`` endpoints into ``tls/`` ones.
    ``link_tls`` (default: ``FLEET_LINK_TLS``) names the TLS set of ``quic/`` links without security.
    ``lease_s`` (default :data:`LEASE_S`) is how long a silent link lives.
    """
    if mode not in ("router", "peer", "client"):
        raise ValueError(f"zenoh mode must be router, peer or client, got {mode!r}")
    security = security or from_env()
    listen, connect = list(listen), list(connect)
    if security is not None:
        listen, connect = [security.endpoint(e) for e in listen], [security.endpoint(e) for e in connect]
    for ep in listen + connect:
        if "/" not in ep:
            raise ValueError(f"a Zenoh endpoint looks like tcp/HOST:PORT, got {ep!r}")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    # No shared-memory transport: fleet messages are small, and each process would map (and
    # count in its resident memory) a 16 MB pool.
    conf.insert_json5("transport/shared_memory/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false" if mode == "client" else "true")
    conf.insert_json5("transport/link/tx/lease", str(int((lease_s or LEASE_S) * 1000)))
    conf.insert_json5("transport/link/tx/keep_alive", str(KEEP_ALIVES))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    elif mode != "router":
        conf.insert_json5("listen/endpoints", "[]")
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
        conf.insert_json5("connect/timeout_ms", str(int(connect_timeout_s * 1000)))
        retry = {"period_init_ms": 50, "period_max_ms": 1000, "period_increase_factor": 1.5}
        conf.insert_json5("connect/retry", json.dumps(retry))
    quic = any(ep.startswith("quic/") for ep in listen + connect)
    if security is not None:
        security.apply(conf, quic=quic)
    if quic and (security is None or not security.tls):
        link_certificates(link_tls).apply_certificates(conf)
    return conf


def link_certificates(path: str | None = None) -> Security:
    """The TLS files of a fleet's ``quic/`` links (QUIC always encrypts): ``path``, else the set ``FLEET_LINK_TLS``
    names."""
    path = path or os.environ.get(LINK_TLS_ENV)
    if not path:
        raise ValueError(f"quic/ endpoints need TLS files: set {LINK_TLS_ENV} to a security file with a tls "
                         f"section (fleet up --link with loss makes one), or FLEET_SECURITY")
    return Security.load(path)


def config_from_args(args: argparse.Namespace, mode: str, **kwargs: Any) -> zenoh.Config:
    """:func:`make_config` from a process's ``--listen``, ``--connect`` and ``--lease`` (any may be absent), as
    :func:`fleet.options.add_zenoh_arguments` and :func:`fleet.options.add_endpoints_argument` declare them;
    ``kwargs`` go to :func:`make_config`."""
    kwargs.setdefault("lease_s", getattr(args, "lease", None))
    return make_config(mode, getattr(args, "listen", None) or [], getattr(args, "connect", None) or [],
                       **kwargs)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``host`` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


@dataclass(frozen=True)
class Item:
    """One received thing: a sample (``payload`` bytes) or a liveliness change (``alive``)."""

    tag: str
    key: str
    payload: bytes = b""
    alive: bool | None = None


class Inbox:
    """A bounded queue fed by Zenoh callbacks; overflow is counted, never blocks Zenoh."""

    def __init__(self, capacity: int = 100_000) -> None:
        self._q: queue.Queue[Item] = queue.Queue(maxsize=capacity)
        self.dropped = 0
        self._lock = threading.Lock()

    def push(self, item: Item) -> None:
        try:
            self._q.put_nowait(item)
        except queue.Full:
            with self._lock:
                self.dropped += 1

    def get(self, timeout: float | None = None) -> Item | None:
        """The next item, or ``None`` after ``timeout`` seconds."""
        try:
            return self._q.get(timeout=timeout)
        except queue.Empty:
            return None


class Node:
    """One process's Zenoh session: subscriptions into an :class:`Inbox`, puts, tokens, queries."""

    def __init__(self, config: zenoh.Config, block: bool = False) -> None:
        """``block``: on a congested link, puts wait instead of dropping (for data that must arrive,
        such as training transitions and weights: a flood of other traffic cannot push it out)."""
        self.block = block
        os.environ.setdefault("ZENOH_RUNTIME", LEAN_RUNTIME)
        try:
            self.session = zenoh.open(config)
        except zenoh.ZError as exc:
            raise ConnectionError(f"cannot open a Zenoh session: {str(exc).split(' at ')[0]}") from None
        self.inbox = Inbox()
        self._entities: list = []
        self._publishers: dict[tuple[str, bool], zenoh.Publisher] = {}
        self._closed = False

    def subscribe(self, key_expr: str, tag: str, direct: Callable[[Item], bool] | None = None) -> None:
        """Samples on ``key_expr`` go to the inbox as ``tag`` items.

        ``direct`` (optional) is offered each item first, on the thread zenoh-python runs this
        subscription's callbacks on: it returns ``True`` when it handled the item (saving the
        hand-off to the process's own loop, a thread wake-up per message), ``False`` to queue
        it. If it raises, an
        ``error`` item carrying the traceback is queued instead, so the process's loop
        decides what a failure means; Zenoh's thread never sees the exception.
        """
        inbox = self.inbox

        def on_sample(sample: zenoh.Sample) -> None:
            item = Item(tag, str(sample.key_expr), sample.payload.to_bytes())
            if direct is not None:
                try:
                    if direct(item):
                        return
                except BaseException:  # noqa: BLE001 - reported through the inbox, never lost
                    item = Item("error", item.key, traceback.format_exc().encode())
            inbox.push(item)

        self._entities.append(self.session.declare_subscriber(key_expr, on_sample))

    def watch_liveliness(self, key_expr: str, tag: str) -> None:
        """Liveliness tokens under ``key_expr``: current ones first (history), then changes."""
        inbox = self.inbox

        def on_change(sample: zenoh.Sample) -> None:
            inbox.push(Item(tag, str(sample.key_expr), alive=sample.kind == zenoh.SampleKind.PUT))

        self._entities.append(self.session.liveliness().declare_subscriber(key_expr, on_change, history=True))

    def token(self, key_expr: str) -> None:
        """Declare a liveliness token; it vanishes when this process dies or closes."""
        self._entities.append(self.session.liveliness().declare_token(key_expr))

    def alive_tokens(self, key_expr: str, timeout: float = 2.0) -> list[str]:
        """Keys of the liveliness tokens alive under ``key_expr`` now."""
        replies = self.session.liveliness().get(key_expr, timeout=timeout)
        return [str(r.ok.key_expr) for r in replies if r.ok is not None]

    def put(self, key_expr: str, msg: object, must_arrive: bool = False, in_order: bool = False) -> None:
        self.put_raw(key_expr, messages.encode(msg), must_arrive, in_order)

    def put_raw(self, key_expr: str, payload: bytes, must_arrive: bool = False, in_order: bool = False) -> None:
        """Publish on ``key_expr`` through a publisher declared once per key (much cheaper per put).

        ``must_arrive``: a message the protocol waits for (a tick, an action, a stop). It goes
        ahead of ordinary data (Zenoh priority ``INTERACTIVE_HIGH``) and, on a congested link,
        waits for room instead of being dropped: a peer that forwards a flood of large messages
        would otherwise drop it and stall a lock-step run for its action timeout.
        ``in_order`` (with ``must_arrive``): it waits for room too, but at the ordinary data's priority, so it
        arrives after everything published on the key before it (Zenoh orders messages within one priority
        only): the last message of a stream, such as the world's final view.
        """
        self._publisher(key_expr, must_arrive, in_order).put(payload)

    def _publisher(self, key_expr: str, must_arrive: bool, in_order: bool = False) -> zenoh.Publisher:
        """The publisher of ``key_expr`` (declared on first use; see :meth:`put_raw` for the flags)."""
        in_order = in_order and must_arrive  # ordinary data is in order already: one publisher for both
        pub = self._publishers.get((key_expr, must_arrive, in_order))
        if pub is None:
            block = self.block or must_arrive
            cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DEFAULT
            prio = zenoh.Priority.INTERACTIVE_HIGH if must_arrive and not in_order else zenoh.Priority.DEFAULT
            pub = self.session.declare_publisher(key_expr, express=True, congestion_control=cc, priority=prio)
            self._publishers[(key_expr, must_arrive, in_order)] = pub
            self._entities.append(pub)
        return pub

    def matched(self, key_expr: str, must_arrive: bool = False, in_order: bool = False) -> bool:
        """Whether some subscriber matches ``key_expr`` now (Zenoh's matching status of its publisher): a sender
        can skip building a message nobody would receive."""
        return self._publisher(key_expr, must_arrive, in_order).matching_status.matching

    def serve(self, key_expr: str, answer: Callable[[], bytes]) -> None:
        """A queryable that replies with ``answer()``; failures become query errors, never crashes."""

        def on_query(query: zenoh.Query) -> None:
            try:
                query.reply(key_expr, answer())
            except Exception as exc:  # never let a query take the process down
                query.reply_err(f"{type(exc).__name__}: {exc}")

        self._entities.append(self.session.declare_queryable(key_expr, on_query))

    def query(self, key_expr: str, timeout: float = 5.0) -> bytes | None:
        """The payload of the first good reply to a query, or ``None``."""
        for reply in self.session.get(key_expr, timeout=timeout):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
        return None

    def close(self) -> None:
        """Undeclare everything and close the session (callbacks would otherwise keep it alive)."""
        if self._closed:
            return
        self._closed = True
        for e in reversed(self._entities):
            with contextlib.suppress(Exception):  # already gone with a dead peer: nothing to undeclare
                e.undeclare()
        self._entities.clear()
        self._publishers.clear()
        self.session.close()

    def __enter__(self) -> Node:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
