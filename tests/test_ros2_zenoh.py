"""ROS 2 over rmw_zenoh (experimental): the bridge's topics seen by plain Zenoh sessions on loopback, with a stand-in
world and a stand-in rmw_zenohd router: data keys, attachments, liveliness tokens, and a late /map subscriber."""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import xxhash
import zenoh
import zenoh.ext as zext

from fleet.live import ATTACHMENT_BYTES, Ros2Link, gid_of, serve
from fleet.rosbag import from_ros, typestore
from fleet.transport import Node, free_port, make_config
from tests.conftest import wait_until
from tests.livefleet import RUN, FakeWorld, fake_map

GRID = "nav_msgs/msg/OccupancyGrid"
POSE = "geometry_msgs/msg/PoseStamped"


def data_key(topic: str, dds: str, msgtype: str) -> str:
    """The key rmw_zenoh's design gives a topic on domain 0, written out here independently of fleet.live."""
    return f"0/{topic}/{dds}/{typestore().hash_rihs01(msgtype)}"


@pytest.fixture
def bridged() -> Iterator[tuple[Ros2Link, zenoh.Session, dict[str, list[zenoh.Sample]]]]:
    """A fake world, a stand-in rmw_zenohd (a router), the bridge publishing on it, and a ROS-side client."""
    world = FakeWorld()
    ros_ep = f"tcp/127.0.0.1:{free_port()}"
    router = Node(make_config("router", listen=[ros_ep]))
    pub_node = Node(make_config("client", connect=[ros_ep]))
    sub_node = Node(make_config("client", connect=[ros_ep]))
    link = Ros2Link(pub_node.session, domain=0)
    stop = threading.Event()
    bridge = threading.Thread(target=serve, args=(RUN, [world.ep], [link]), kwargs={"stop": stop}, daemon=True)
    got: dict[str, list[zenoh.Sample]] = {"map": [], "pose": []}
    sub_node.session.declare_subscriber(data_key("map", "nav_msgs::msg::dds_::OccupancyGrid_", GRID),
                                        lambda s: got["map"].append(s))
    sub_node.session.declare_subscriber(data_key("robot_0/pose", "geometry_msgs::msg::dds_::PoseStamped_", POSE),
                                        lambda s: got["pose"].append(s))
    world.thread.start()
    bridge.start()
    try:
        yield link, sub_node.session, got
    finally:
        stop.set()
        bridge.join(timeout=10)
        link.close()
        for n in (sub_node, pub_node, router):
            n.close()
        world.close()


def test_topics_arrive_with_rmw_zenoh_attachments(bridged: tuple) -> None:
    link, _, got = bridged
    wait_until(lambda: got["map"] and len(got["pose"]) >= 3)
    ts = typestore()
    grid = ts.deserialize_cdr(got["map"][0].payload.to_bytes(), GRID)
    assert np.array_equal(from_ros(grid.data, grid.info.height, grid.info.width), fake_map())
    seqs = []
    for s in got["pose"][:3]:
        raw = s.attachment.to_bytes()
        assert len(raw) == ATTACHMENT_BYTES == 33
        seq, stamp, n, gid = struct.unpack("<qqB16s", raw)
        assert n == 16 and abs(stamp - time.time_ns()) < 60e9
        # the same bytes as zenoh-ext serialization of (int64, int64, std::array<uint8_t, 16>): rmw_zenoh's
        assert zext.z_deserialize(tuple[zext.Int64, zext.Int64, list[zext.UInt8]], s.attachment) == (
            seq, stamp, list(gid))
        seqs.append(seq)
        assert ts.deserialize_cdr(s.payload.to_bytes(), POSE).header.frame_id == "map"
    assert seqs == list(range(seqs[0], seqs[0] + 3)) and seqs[0] >= 1
    assert struct.unpack("<q", got["map"][0].attachment.to_bytes()[:8])[0] == 1


def test_liveliness_tokens_follow_rmw_zenoh(bridged: tuple) -> None:
    link, session, got = bridged
    wait_until(lambda: got["map"] and got["pose"])
    zid = str(link.session.info.zid())
    keys = {str(r.ok.key_expr) for r in session.liveliness().get("@ros2_lv/0/**", timeout=2.0) if r.ok is not None}
    assert f"@ros2_lv/0/{zid}/0/0/NN/%/%/fleet_explore" in keys
    hash_map = typestore().hash_rihs01(GRID)
    maps = [k for k in keys if "/MP/" in k and "/%map/" in k]
    assert len(maps) == 1
    parts = maps[0].split("/")
    assert parts[:4] == ["@ros2_lv", "0", zid, "0"] and int(parts[4]) > 0
    assert parts[5:] == ["MP", "%", "%", "fleet_explore", "%map", "nav_msgs::msg::dds_::OccupancyGrid_", hash_map,
                         ":1:,1:,:,:,,"]  # transient-local, keep-last 1; the rest rmw_zenoh's defaults
    pose = next(k for k in keys if "/%robot_0%pose/" in k)
    assert pose.endswith("/geometry_msgs::msg::dds_::PoseStamped_/" + typestore().hash_rihs01(POSE) + "/::,10:,:,:,,")
    for sample, token in ((got["map"][0], maps[0]), (got["pose"][0], pose)):  # each attachment's GID: its token's
        assert sample.attachment.to_bytes()[17:] == xxhash.xxh3_128_intdigest(token.encode()).to_bytes(16, "little")


@pytest.mark.parametrize(("token", "gid"), [
    ("@ros2_lv/0/999bf91283606d2068c7524e5badfa6c/0/0/NN/%/%/fleet_explore", "04ea65db6917ada268c54fa89cf31218"),
    ("@ros2_lv/0/999bf91283606d2068c7524e5badfa6c/0/1/MP/%/%/fleet_explore/%map/nav_msgs::msg::dds_::OccupancyGrid_/"
     "RIHS01_8d348150c12913a31ee0ec170fbf25089e4745d17035792a1ba94d6f0bc0cfc7/:1:,1:,:,:,,",
     "ff57fc7aa65349e40bd1895acfde23fe")])
def test_gid_is_rmw_zenohs_hash_of_the_token(token: str, gid: str) -> None:
    """Golden GIDs from a port of rmw_zenoh's own simplified_xxhash3.cpp (not xxhash): the 17..128-byte and
    129..240-byte paths that node and publisher tokens take, low64 then high64 as its memcpy lays them out."""
    assert gid_of(token).hex() == gid


def test_a_late_subscriber_still_gets_the_map(bridged: tuple) -> None:
    """/map is transient-local: an AdvancedSubscriber with history (what rmw_zenoh declares for such a
    subscription) that comes after the map was published gets it from the publisher's cache."""
    link, session, got = bridged
    wait_until(lambda: got["map"])
    time.sleep(1.5)  # the fake world's map never changes: no further /map message
    n = len(got["map"])
    late: list[zenoh.Sample] = []
    sub = zext.declare_advanced_subscriber(session, data_key("map", "nav_msgs::msg::dds_::OccupancyGrid_", GRID),
                                           lambda s: late.append(s),
                                           history=zext.HistoryConfig(detect_late_publishers=True))
    try:
        wait_until(lambda: late, timeout=10)
    finally:
        sub.undeclare()
    assert len(got["map"]) == n  # it came from the cache, not a new publication
    grid = typestore().deserialize_cdr(late[0].payload.to_bytes(), GRID)
    assert np.array_equal(from_ros(grid.data, grid.info.height, grid.info.width), fake_map())
    assert len(late[0].attachment.to_bytes()) == ATTACHMENT_BYTES
