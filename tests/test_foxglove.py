"""The live Foxglove server: a real Foxglove WebSocket client (websockets, the Foxglove WebSocket protocol v1) sees
the channels advertised, subscribes, and decodes the map and a pose with rosbags; against a stand-in world over
real Zenoh (quick) and against a real ``fleet up --foxglove`` (slow)."""

from __future__ import annotations

import asyncio
import json
import socket
import struct
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import websockets

from fleet.live import FoxgloveLink, schema_text, serve
from fleet.rosbag import from_ros, typestore
from fleet.transport import free_port
from tests.conftest import FLEET
from tests.livefleet import RUN, FakeWorld, fake_map

# The protocol's names: foxglove-sdk 0.30's server speaks it as "foxglove.sdk.v1" and rejects a client offering only
# the older "foxglove.websocket.v1" (the same ops and binary frames); Foxglove's app offers both.
SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]


async def foxglove_client(port: int, topics: set[str], timeout: float = 60.0) -> dict:
    """Connect as Foxglove does, subscribe to ``topics`` once advertised, return the first payload of each."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS,
                                          max_size=None)
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)
    channels: dict[str, dict] = {}
    waiting: dict[str, float] = {}  # advertised, not yet subscribed: when it was advertised
    subs: dict[int, str] = {}
    got: dict[str, tuple[int, bytes]] = {}
    async with ws:
        assert ws.subprotocol in SUBPROTOCOLS
        while set(got) < topics:
            if time.monotonic() > deadline:
                raise TimeoutError(f"got {sorted(got)} of {sorted(topics)}; advertised {sorted(channels)}")
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=0.1)
            except TimeoutError:
                frame = b""
            if isinstance(frame, str):
                op = json.loads(frame)
                if op["op"] == "advertise":
                    for c in op["channels"]:
                        if c["topic"] in topics and c["topic"] not in channels:
                            channels[c["topic"]] = c
                            waiting[c["topic"]] = time.monotonic()
            elif frame[:1] == b"\x01":
                sid, stamp = struct.unpack_from("<IQ", frame, 1)
                got.setdefault(subs[sid], (stamp, bytes(frame[13:])))
            # The server may not know a channel for a moment after advertising it (it then drops the
            # subscription as "unknown channel"): subscribe a little later.
            due = [t for t, when in waiting.items() if time.monotonic() - when > 0.3]
            if due:
                for t in due:
                    subs[len(subs) + 1] = t
                    del waiting[t]
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                    {"id": sid, "channelId": channels[t]["id"]} for sid, t in subs.items() if t in due]}))
    return {"channels": channels, "messages": got}


def test_foxglove_serves_the_map_and_poses_of_a_run() -> None:
    world = FakeWorld()
    port = free_port()
    link = FoxgloveLink("127.0.0.1", port)
    stop = threading.Event()
    bridge = threading.Thread(target=serve, args=(RUN, [world.ep], [link]), kwargs={"stop": stop}, daemon=True)
    try:
        world.thread.start()
        bridge.start()
        seen = asyncio.run(foxglove_client(port, {"/map", "/robot_0/pose", "/tf", "/exploration/coverage"}))
    finally:
        stop.set()
        bridge.join(timeout=10)
        link.close()
        world.close()
    ch = seen["channels"]
    assert ch["/map"]["encoding"] == "cdr" and ch["/map"]["schemaEncoding"] == "ros2msg"
    assert ch["/map"]["schemaName"] == "nav_msgs/msg/OccupancyGrid"
    assert ch["/map"]["schema"] == schema_text("nav_msgs/msg/OccupancyGrid")
    ts = typestore()
    _, raw_map = seen["messages"]["/map"]
    grid = ts.deserialize_cdr(raw_map, "nav_msgs/msg/OccupancyGrid")
    assert (grid.info.height, grid.info.width) == (12, 20) and grid.header.frame_id == "map"
    assert np.array_equal(from_ros(grid.data, 12, 20), fake_map())
    stamp, raw_pose = seen["messages"]["/robot_0/pose"]
    pose = ts.deserialize_cdr(raw_pose, "geometry_msgs/msg/PoseStamped")
    assert 3.5 <= pose.pose.position.x <= 12.5 and pose.pose.position.y == pytest.approx(12 - 5 - 0.5)
    assert stamp == pose.header.stamp.sec * 10**9 + pose.header.stamp.nanosec  # log time = the step clock
    tf = ts.deserialize_cdr(seen["messages"]["/tf"][1], "tf2_msgs/msg/TFMessage")
    assert tf.transforms[0].child_frame_id == "robot_0/base_link"
    assert ts.deserialize_cdr(seen["messages"]["/exploration/coverage"][1], "std_msgs/msg/Float32").data == 0.5


class CountingLink(FoxgloveLink):
    """A Foxglove link that notes the topics it was given messages for."""

    def __init__(self, host: str, port: int) -> None:
        super().__init__(host, port)
        self.sent: list[str] = []

    def send(self, topic: str, msgtype: str, stamp_ns: int, data: bytes, latched: bool) -> None:
        self.sent.append(topic)
        super().send(topic, msgtype, stamp_ns, data, latched)


def test_only_subscribed_topics_are_built() -> None:
    """No client, no messages (the topics are still advertised); a client of one topic gets only that one."""
    world = FakeWorld()
    port = free_port()
    link = CountingLink("127.0.0.1", port)
    stop = threading.Event()
    bridge = threading.Thread(target=serve, args=(RUN, [world.ep], [link]), kwargs={"stop": stop}, daemon=True)
    try:
        world.thread.start()
        bridge.start()
        deadline = time.monotonic() + 30
        while not {"/map", "/robot_0/pose", "/tf"} <= set(link.channels) and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.5)  # past a map period: a map would have been sent by now
        assert {"/map", "/robot_0/pose", "/tf", "/exploration/coverage"} <= set(link.channels)
        assert link.sent == []
        seen = asyncio.run(foxglove_client(port, {"/robot_0/pose"}))
    finally:
        stop.set()
        bridge.join(timeout=10)
        link.close()
        world.close()
    assert set(link.sent) == {"/robot_0/pose"}
    pose = typestore().deserialize_cdr(seen["messages"]["/robot_0/pose"][1], "geometry_msgs/msg/PoseStamped")
    assert pose.header.frame_id == "map"


@pytest.mark.slow
@pytest.mark.e2e
def test_fleet_up_with_foxglove(tmp_path: Path, room_yaml: Path) -> None:
    port = free_port()
    fleet = subprocess.Popen([*FLEET, "up", "--map", str(room_yaml), "--starts", "60,60", "150,150", "--clock",
                              "realtime", "--speeds", "100", "--foxglove", str(port), "--out", str(tmp_path / "run"),
                              "--quiet", "--no-plot", "--timeout", "60"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        seen = asyncio.run(foxglove_client(port, {"/map", "/robot_1/pose", "/robot_1/path"}, timeout=120))
        out, err = fleet.communicate(timeout=120)
    finally:
        if fleet.poll() is None:
            fleet.terminate()
            fleet.wait(timeout=30)
    assert fleet.returncode == 0, err
    ts = typestore()
    grid = ts.deserialize_cdr(seen["messages"]["/map"][1], "nav_msgs/msg/OccupancyGrid")
    assert (grid.info.height, grid.info.width) == (250, 250)
    assert grid.info.resolution == pytest.approx(0.1)  # room.yaml's
    assert (grid.data == 0).sum() > 0
    pose = ts.deserialize_cdr(seen["messages"]["/robot_1/pose"][1], "geometry_msgs/msg/PoseStamped")
    assert pose.header.frame_id == "map"
    live = next(p for p in json.loads((tmp_path / "run" / "metrics.json").read_text())["processes"]
                if p["name"] == "foxglove")
    assert live["exit_code"] == 0  # it ended with the run, by itself


@pytest.mark.slow
def test_up_fails_at_once_when_the_foxglove_port_is_taken(tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        r = subprocess.run([*FLEET, "up", "--map", "office", "--foxglove", str(s.getsockname()[1]), "--out",
                            str(tmp_path / "run"), "--quiet", "--no-plot"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1
    assert "Failed to bind port" in r.stderr and "the run could not start" in r.stderr
