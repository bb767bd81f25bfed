"""Live ROS 2 views of a running fleet: a Foxglove WebSocket server, and (experimental) rmw_zenoh topics.

A :class:`Bridge` joins the fleet as one more Zenoh client, as the dashboard does (it reuses the dashboard's
:class:`fleet.feed.Feed`: the world's map queryable, the world's views (ten a second at most), the robots'
liveliness), and ten times a second turns what changed into ROS 2 messages with the bag's builders
(:class:`fleet.rosbag.RosMessages`, Jazzy types, CDR): the same topics and bytes as ``fleet explore --rosbag``.
``/map`` goes out at most once a second (only when it changed), paths every two seconds, poses and ``/tf`` for
every live robot, coverage and distance when the world's status moves on, goals when they change. Stamps are
the step clock of the bags (step k is ``k * dt`` s), the step being the world's last view's.

Links (where the messages go):

- :class:`FoxgloveLink`: a Foxglove WebSocket server (``foxglove-sdk``), one channel per topic with message
  encoding ``cdr`` and schema encoding ``ros2msg``; a client that subscribes to ``/map`` gets the last map at once.
- :class:`Ros2Link` (experimental): the topics published over Zenoh as rmw_zenoh_cpp publishes them, so that
  ROS 2 nodes using ``RMW_IMPLEMENTATION=rmw_zenoh_cpp`` behind the same ``rmw_zenohd`` router see them. It
  follows the format of rmw_zenoh_cpp's Zenoh 1.x releases (0.2.x on Jazzy, the ``rolling`` branch of 2025):

  - data key ``<domain>/<topic without its leading />/<pkg>::msg::dds_::<Type>_/RIHS01_<sha256 hex>``;
  - attachment (zenoh-ext serialization, 33 bytes): int64 sequence number (1, 2, ...), int64 source timestamp
    (wall clock, ns), the 16-byte publisher GID as a sequence (length byte 16, then the bytes), little-endian;
  - liveliness tokens ``@ros2_lv/<domain>/<zid>/<node id>/<node id>/NN/<enclave>/<namespace>/<node>`` for the
    node and ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/MP/<enclave>/<namespace>/<node>/<topic>/<type>/
    <hash>/<qos>`` per publisher, ``/`` in names written ``%``, the QoS as rmw_zenoh writes it (only what differs
    from its defaults: reliable, volatile, keep-last 42, e.g. ``::,10:,:,:,,``);
  - ``/map`` transient-local: a zenoh-ext AdvancedPublisher with a one-sample cache, publisher detection and
    sporadic heartbeats (500 ms), so a late rmw_zenoh subscription (an AdvancedSubscriber asking for history)
    gets the last map.

  - the GID (in the attachment) is rmw_zenoh's: XXH3-128 (seed 0) of the publisher's liveliness token, its low
    64 bits then its high 64 bits, little-endian (``Entity``'s constructor in ``liveliness_utils.cpp``, since
    ros2/rmw_zenoh#298, October 2024), so a ROS node sees the GID a rmw_zenoh publisher with this token would have.

  What differs: it was checked against plain Zenoh subscribers, not a ROS 2 install. rmw_zenoh 0.1.x (Humble,
  Zenoh 0.11) used another attachment and no AdvancedPublisher.

    fleet up ... --foxglove [PORT]
    fleet watch --run NAME --connect ENDPOINT --foxglove [PORT]
    fleet ros2 --connect tcp/ROS_HOST:7447 (--fleet DIR | --run NAME [--fleet-connect ENDPOINT])
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import struct
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import xxhash
import zenoh

from fleet import messages as msg
from fleet.feed import Feed
from fleet.options import add_options
from fleet.rosbag import DT, FRONTIER_TOPIC, GRID, MAP_TOPIC, MARKERS, RosMessages, typestore
from fleet.settings import LiveSettings
from fleet.transport import Node, make_config
from world.maps import MapError

log = logging.getLogger(__name__)

FOXGLOVE_PORT = 8766  # next to the dashboard's 8765
ROS_NODE = "fleet_explore"
MAP_PERIOD_S = 1.0
PATH_PERIOD_S = 2.0
ATTACHMENT_BYTES = 33  # int64 + int64 + (length byte + 16-byte GID)
HEARTBEAT_S = 0.5  # rmw_zenoh's SAMPLE_MISS_DETECTION_HEARTBEAT_PERIOD for reliable transient-local publishers


class Link(Protocol):
    """Where live ROS 2 messages go: one call per serialized message."""

    def wants(self, topic: str, msgtype: str) -> bool:
        """Whether a message on ``topic`` would reach anyone now (asking may advertise the topic)."""

    def send(self, topic: str, msgtype: str, stamp_ns: int, data: bytes, latched: bool) -> None:
        """Publish ``data`` (CDR) on ``topic``; ``latched``: late subscribers get the last one."""

    def tick(self) -> None:
        """Called once per bridge period (resend latched messages a new subscriber waits for)."""

    def close(self) -> None:
        """Stop serving."""


class LiveMessages(RosMessages):
    """The bag's message builders, each message serialized once and handed to every link."""

    def __init__(self, shape: tuple[int, int], resolution: float, origin: Sequence[float], links: Sequence[Link],
                 dt: float = DT) -> None:
        super().__init__(shape, resolution, origin, dt)
        self.links = list(links)
        self.sent = 0

    def wanted(self, topic: str, msgtype: str) -> bool:
        """Whether some link has a subscriber for ``topic`` (each link is asked: the question advertises it)."""
        return any([link.wants(topic, msgtype) for link in self.links])

    def emit(self, topic: str, msgtype: str, step: int, message: Any, latched: bool = False) -> None:
        """Serialize (CDR) and send on every link that wants it."""
        data = bytes(self.ts.serialize_cdr(message, msgtype))
        for link in self.links:
            if link.wants(topic, msgtype):
                link.send(topic, msgtype, self.ns(step), data, latched)
        self.sent += 1


def schema_text(msgtype: str) -> str:
    """The ``ros2msg`` schema of a type: its definition and its dependencies' (as MCAP files carry them)."""
    return typestore().generate_msgdef(msgtype, ros_version=2)[0]


class FoxgloveLink:
    """A Foxglove WebSocket server (foxglove-sdk) with one ``cdr`` / ``ros2msg`` channel per topic."""

    def __init__(self, host: str = "127.0.0.1", port: int = FOXGLOVE_PORT) -> None:
        import foxglove

        self._fg = foxglove
        self.context = foxglove.Context()
        self.channels: dict[str, Any] = {}
        self.latched: dict[str, tuple[int, bytes]] = {}
        self.wanted: set[str] = set()  # latched topics a client just subscribed to
        self.lock = threading.Lock()
        link = self

        class Listener(foxglove.ServerListener):
            """Notes subscriptions to latched topics (the server's thread only records them)."""

            def on_subscribe(self, client: Any, channel: Any) -> None:
                with link.lock:
                    link.wanted.add(channel.topic)

        self.server = foxglove.start_server(name="fleet", host=host, port=port, context=self.context,
                                            server_listener=Listener())
        self.port = self.server.port

    def _channel(self, topic: str, msgtype: str) -> Any:
        ch = self.channels.get(topic)
        if ch is None:
            schema = self._fg.Schema(name=msgtype, encoding="ros2msg", data=schema_text(msgtype).encode())
            ch = self._fg.Channel(topic, schema=schema, message_encoding="cdr", context=self.context)
            self.channels[topic] = ch
        return ch

    def wants(self, topic: str, msgtype: str) -> bool:
        """Whether a client subscribes to the topic's channel (advertised here on first ask)."""
        return self._channel(topic, msgtype).has_sinks()

    def send(self, topic: str, msgtype: str, stamp_ns: int, data: bytes, latched: bool) -> None:
        """Log the message on its channel, stamped with the step clock."""
        self._channel(topic, msgtype).log(data, log_time=stamp_ns)
        if latched:
            self.latched[topic] = (stamp_ns, data)

    def tick(self) -> None:
        """Resend the last message of a latched topic someone subscribed to since the last tick."""
        with self.lock:
            wanted, self.wanted = self.wanted, set()
        for topic in wanted:
            if topic in self.latched:
                stamp, data = self.latched[topic]
                self.channels[topic].log(data, log_time=stamp)

    def close(self) -> None:
        self.server.stop()


def dds_type(msgtype: str) -> str:
    """``nav_msgs/msg/OccupancyGrid`` -> ``nav_msgs::msg::dds_::OccupancyGrid_`` (the name rmw_zenoh uses)."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def mangle(name: str) -> str:
    """A ROS name as one key-expression chunk: ``/`` written ``%`` (rmw_zenoh's mangle_name)."""
    return name.replace("/", "%")


def qos_text(latched: bool) -> str:
    """The QoS chunk of a publisher token: reliable, keep-last 10 (volatile) or 1 (transient-local)."""
    durability = "1" if latched else ""  # RMW_QOS_POLICY_DURABILITY_TRANSIENT_LOCAL; volatile is the default
    depth = "1" if latched else "10"
    return f":{durability}:,{depth}:,:,:,,"


def gid_of(token_key: str) -> bytes:
    """rmw_zenoh's 16-byte GID of an entity: XXH3-128 of its liveliness token, low then high 64 bits, LE."""
    return xxhash.xxh3_128_intdigest(token_key.encode()).to_bytes(16, "little")


def attachment(seq: int, stamp_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's attachment: sequence number, source timestamp, GID (zenoh-ext serialization)."""
    return struct.pack("<qqB16s", seq, stamp_ns, len(gid), gid)


@dataclass
class _Publisher:
    key: str
    token_key: str
    gid: bytes
    publisher: Any
    token: Any
    seq: int = 0


class Ros2Link:
    """The topics over Zenoh the way rmw_zenoh_cpp publishes them (experimental: see the module docstring)."""

    def __init__(self, session: zenoh.Session, domain: int = 0, node: str = ROS_NODE, namespace: str = "/") -> None:
        self.session, self.domain = session, domain
        self.zid = str(session.info.zid())
        self.nid = 0
        self.prefix = f"@ros2_lv/{domain}/{self.zid}/{self.nid}"
        self.node_names = f"{mangle('/')}/{mangle(namespace)}/{node}"  # enclave, namespace, node name
        self.node_key = f"{self.prefix}/{self.nid}/NN/{self.node_names}"
        self.node_token = session.liveliness().declare_token(self.node_key)
        self.publishers: dict[str, _Publisher] = {}

    def topic_key(self, topic: str, msgtype: str) -> str:
        """The data key expression of ``topic``."""
        return f"{self.domain}/{topic.strip('/')}/{dds_type(msgtype)}/{typestore().hash_rihs01(msgtype)}"

    def _declare(self, topic: str, msgtype: str, latched: bool) -> _Publisher:
        import zenoh.ext as zext

        key = self.topic_key(topic, msgtype)
        eid = len(self.publishers) + 1
        token_key = (f"{self.prefix}/{eid}/MP/{self.node_names}/{mangle(topic)}/{dds_type(msgtype)}/"
                     f"{typestore().hash_rihs01(msgtype)}/{qos_text(latched)}")
        if latched:
            pub = zext.declare_advanced_publisher(
                self.session, key, cache=zext.CacheConfig(max_samples=1), publisher_detection=True,
                sample_miss_detection=zext.MissDetectionConfig(sporadic_heartbeat=HEARTBEAT_S),
                reliability=zenoh.Reliability.RELIABLE, congestion_control=zenoh.CongestionControl.DROP)
        else:
            pub = self.session.declare_publisher(key, reliability=zenoh.Reliability.RELIABLE,
                                                 congestion_control=zenoh.CongestionControl.DROP)
        token = self.session.liveliness().declare_token(token_key)
        self.publishers[topic] = p = _Publisher(key, token_key, gid_of(token_key), pub, token)
        return p

    def wants(self, topic: str, msgtype: str) -> bool:
        """Always: remote ROS subscribers are not tracked (a late one of ``/map`` gets the publisher's cache)."""
        return True

    def send(self, topic: str, msgtype: str, stamp_ns: int, data: bytes, latched: bool) -> None:
        """Put the CDR bytes on the topic's key with rmw_zenoh's attachment."""
        p = self.publishers.get(topic) or self._declare(topic, msgtype, latched)
        p.seq += 1
        p.publisher.put(data, attachment=attachment(p.seq, time.time_ns(), p.gid))

    def tick(self) -> None:
        """Nothing to do: the AdvancedPublisher's cache answers late subscribers."""

    def close(self) -> None:
        for p in self.publishers.values():
            with contextlib.suppress(Exception):
                p.token.undeclare()
                p.publisher.undeclare()
        with contextlib.suppress(Exception):
            self.node_token.undeclare()


class Bridge:
    """Follows a run over Zenoh and publishes its ROS 2 topics on the links, every ``period_s``."""

    def __init__(self, node: Node, run: str, links: Sequence[Link], resolution: float = 1.0,
                 origin: Sequence[float] = (0.0, 0.0, 0.0), dt: float = DT, period_s: float = 0.1) -> None:
        self.feed = Feed(node, run)
        self.links, self.resolution, self.origin, self.dt, self.period_s = list(links), resolution, origin, dt, period_s
        self.out: LiveMessages | None = None
        self.last_map = self.last_paths = -1e9
        self.map_dirty = True
        self.step = -1
        self.goals: dict[int, Any] = {}

    def ready(self) -> bool:
        """Fetch the world's map once (``False`` while the run has not started)."""
        if self.out is None and self.feed.fetch_map():
            self.out = LiveMessages(self.feed.map.shape, self.resolution, self.origin, self.links, self.dt)
        return self.out is not None

    def publish(self, final: bool = False) -> None:
        """What changed since the last call, as ROS 2 messages (``final``: the map and paths too, now)."""
        self.feed.poll()
        out, feed = self.out, self.feed
        if out is None:
            return
        st = feed.status
        step = st.step if st is not None else 0
        trail, feed.new_trail = feed.new_trail, {}
        for u, cells in trail.items():
            for cell in cells[:-1]:
                out.track(step, u, cell)
        out.poses(step, {u: p for u, p in sorted(feed.poses.items()) if u in feed.alive or u in trail})
        if st is not None and st.step != self.step:
            out.progress(step, st.coverage, st.distance)
            self.step = st.step
        if feed.goals != self.goals:
            out.goals(step, dict(feed.goals))
            self.goals = dict(feed.goals)
        self.map_dirty |= bool(feed.changed)
        feed.changed = []
        now = time.monotonic()
        if self.map_dirty and (final or now - self.last_map >= MAP_PERIOD_S) and (
                out.wanted(MAP_TOPIC, GRID) or out.wanted(FRONTIER_TOPIC, MARKERS)):  # else kept dirty for later
            out.map(step, feed.map)
            self.map_dirty, self.last_map = False, now
        if final or now - self.last_paths >= PATH_PERIOD_S:
            for u in sorted(out.trails):
                out.path(step, u)
            self.last_paths = now
        for link in self.links:
            link.tick()

    @property
    def done(self) -> bool:
        """The world said the run is over."""
        return self.feed.status is not None and self.feed.status.done

    def run(self, stop: threading.Event, until_done: bool = False) -> None:
        """Publish until ``stop`` is set (or, with ``until_done``, the run ends); bad input is counted, not fatal."""
        while not stop.is_set():
            if not self.ready():
                stop.wait(0.5)
                continue
            self.publish(final=until_done and self.done)
            if until_done and self.done:
                return
            stop.wait(self.period_s)


def map_frame(spec: str | None) -> tuple[float, tuple[float, float, float]]:
    """The resolution and origin of the run's map (``--map``; 1 m and 0 without one, or if it cannot be read)."""
    if not spec:
        return 1.0, (0.0, 0.0, 0.0)
    from fleet.rosbag import open_map

    try:
        truth = open_map(spec)
    except (MapError, OSError, ValueError) as exc:
        log.warning(f"fleet live: map {spec}: {exc}; using 1 m cells at the origin")
        return 1.0, (0.0, 0.0, 0.0)
    return truth.resolution, truth.origin


TOPIC_TYPES = (GRID, MARKERS, "geometry_msgs/msg/PoseStamped", "nav_msgs/msg/Path", "tf2_msgs/msg/TFMessage",
               "std_msgs/msg/Float32")


def warm_up() -> None:
    """Load the typestore and generate its CDR serializers now, before serving, not during the run."""
    ts = typestore()
    for msgtype in TOPIC_TYPES:
        ts.get_msgdef(msgtype)


def ready_key(run: str, pid: int) -> str:
    """The liveliness token a bridge declares once it serves (the launcher waits for it)."""
    return msg.key(run, "alive", "live", pid)


def serve(run: str, connect: list[str], links: Sequence[Link], map_spec: str | None = None,
          stop: threading.Event | None = None, until_done: bool = False, dt: float = DT) -> None:
    """Bridge the run ``run`` (fleet endpoints ``connect``) to ``links`` until stopped."""
    resolution, origin = map_frame(map_spec)
    warm_up()
    with Node(make_config("client", connect=connect)) as node:
        bridge = Bridge(node, run, links, resolution, origin, dt)
        node.token(ready_key(run, os.getpid()))
        bridge.run(stop or threading.Event(), until_done)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of the live bridge process (``python -m fleet.live``)."""
    add_options(p, LiveSettings)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fleet live", description="Live ROS 2 views (Foxglove, rmw_zenoh) of a fleet.")
    add_arguments(p)
    a = p.parse_args(argv)
    try:
        msg.check_run_name(a.run)
    except ValueError as exc:
        p.error(str(exc))
    if a.foxglove is None and not a.ros2:
        p.error("say where to publish: --foxglove PORT and/or --ros2 ENDPOINT")
    links: list[Link] = []
    with contextlib.ExitStack() as nodes:  # the ROS 2 session, if any, closes after the links that use it
        try:
            if a.foxglove is not None:
                fox = FoxgloveLink(a.host, a.foxglove)
                links.append(fox)
                print(f"fleet live: Foxglove on ws://{a.host}:{fox.port}", file=sys.stderr, flush=True)
            if a.ros2:
                ros_node = nodes.enter_context(Node(make_config("client", connect=a.ros2)))
                links.append(Ros2Link(ros_node.session, a.domain))
                log.info(f"fleet live: ROS 2 topics (rmw_zenoh, domain {a.domain}) through {', '.join(a.ros2)}")
            serve(a.run, a.connect, links, a.map, until_done=a.until_done, dt=a.dt)
        except (ConnectionError, RuntimeError) as exc:  # no router, or the Foxglove port is taken
            log.error(f"fleet live: error: {exc}")
            return 3
        except KeyboardInterrupt:
            return 0
        finally:
            for link in links:
                with contextlib.suppress(Exception):
                    link.close()
    return 0


if __name__ == "__main__":
    from fleet.options import setup_logging

    setup_logging()
    sys.exit(main())
