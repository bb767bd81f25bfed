"""The world process's core and clocks, driven through their public interface on real Zenoh sessions.

A real :class:`WorldCore` listens on loopback; the test plays both robots from a second session
(their liveliness tokens, hellos and actions cross Zenoh), or hands the core received items
directly where a test is about what the core does with one message.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from fleet import messages as m
from fleet.clocks import LockstepClock, RealtimeClock, clock_type
from fleet.membership import within
from fleet.transport import Item, Node, free_port, make_config
from fleet.world_core import WorldCore, WorldSettings
from fleet.world_state import StateSaver, read_state
from world.grid import is_valid_move
from world.maps import MapError

from .conftest import wait_until

RUN = "wn"


@pytest.fixture
def robots() -> Iterator[tuple[Node, Node]]:
    """The world's session (listening on loopback) and a second session that plays the robots."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with (Node(make_config("peer", listen=[endpoint])) as world_node,
          Node(make_config("client", connect=[endpoint])) as robot_node):
        yield world_node, robot_node


@pytest.fixture
def world(tmp_path: Path, room_yaml: Path, robots: tuple[Node, Node]) -> WorldCore:
    """A started two-robot world: both robots' tokens and hellos came over Zenoh, each has its first tick."""
    world_node, robot_node = robots
    core = WorldCore(WorldSettings(RUN, str(room_yaml), 2, tmp_path, starts=[(60, 60), (150, 150)],
                                   startup_timeout_s=10.0), world_node)
    for u in (0, 1):
        robot_node.token(m.key(RUN, "alive", "robot", u))

    def tokens_seen() -> bool:
        core.pump(0.05)
        return core.roster.tokens >= {0, 1}

    wait_until(tokens_seen, what="the robots' liveliness tokens at the world")
    for u in (0, 1):
        robot_node.put(m.key(RUN, "robot", u, "hello"), m.Hello(u, "greedy", False, None, 1000 + u))
    core.start()
    for mem in core.live():
        core.send_tick(mem)
    return core


def action(wn: WorldCore, robot: int, move, seq: int | None = None, key_robot: int | None = None) -> Item:
    """A received action item from ``robot`` (on ``key_robot``'s key) answering its last tick (or ``seq``)."""
    mem = wn.members[robot]
    a = m.Action(mem.seq if seq is None else seq, robot, move, None, m.Cells.empty(), 0)
    return Item("action", m.key(RUN, "robot", robot if key_robot is None else key_robot, "action"), m.encode(a))


def put_action(robot_node: Node, wn: WorldCore, robot: int, move) -> None:
    """``robot`` answers its last tick over Zenoh."""
    a = m.Action(wn.members[robot].seq, robot, move, None, m.Cells.empty(), 0)
    robot_node.put(m.key(RUN, "robot", robot, "action"), a, must_arrive=True)


def legal_step(wn: WorldCore, robot: int) -> tuple[int, int]:
    r, c = wn.world.poses[wn.members[robot].index]
    return next((r + dr, c + dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1)
                if (dr or dc) and is_valid_move(wn.truth.free, (r, c), (r + dr, c + dc)))


def test_the_world_starts_with_the_robots_that_said_hello(world: WorldCore) -> None:
    assert [mem.robot for mem in world.live()] == [0, 1] and world.world.poses == [(60, 60), (150, 150)]
    assert [world.members[u].pid for u in (0, 1)] == [1000, 1001] and not world.joining


def test_an_illegal_move_does_not_use_up_the_tick(world: WorldCore) -> None:
    r, c = world.world.poses[0]
    world.handle(action(world, 0, (r + 40, c + 40)))  # a sniffed tick answered with a jump, ahead of the robot
    assert world.rejected["action: illegal move"] == 1 and 0 not in world.actions
    step = legal_step(world, 0)
    world.handle(action(world, 0, step))  # the robot's real answer is still taken
    assert world.actions[0].move == step
    world.handle(action(world, 0, step))  # and only once
    assert world.rejected["action: stale or replayed"] == 1


def test_actions_with_a_wrong_sequence_or_forged_id_are_dropped(world: WorldCore) -> None:
    world.handle(action(world, 1, legal_step(world, 1), seq=world.members[1].seq + 1))
    world.handle(action(world, 0, legal_step(world, 0), key_robot=1))
    assert world.actions == {}
    assert world.rejected["action: stale or replayed"] == 1 and world.rejected["action: forged robot id"] == 1


def test_realtime_answers_each_action_at_once(world: WorldCore) -> None:
    clock = RealtimeClock(world)
    seq0 = world.members[0].seq
    step = legal_step(world, 0)
    world.handle(action(world, 0, step))
    clock.answer()
    assert world.world.poses[0] == step and world.members[0].seq == seq0 + 1 and world.actions == {}


def test_within_is_a_subset_test_on_a_sorted_set() -> None:
    served = np.array([3, 8, 9, 20])
    assert within(np.zeros(0, np.int64), served) and within(np.array([20, 3]), served)
    assert not within(np.array([4]), served) and not within(np.array([21]), served)
    assert not within(np.array([1]), np.zeros(0, np.int64))


def test_a_lockstep_step_ends_on_zenohs_thread_when_the_last_action_comes(
        world: WorldCore, robots: tuple[Node, Node]) -> None:
    """Actions taken by the clock's handler on the subscription's thread move each robot as it acts; the
    last one ends the step and sends the next ticks, with no help from a main loop."""
    clock = LockstepClock(world)
    with world.lock:
        clock.begin()
    seqs = {u: world.members[u].seq for u in (0, 1)}
    moves = {u: legal_step(world, u) for u in (0, 1)}
    for u in (0, 1):
        put_action(robots[1], world, u, moves[u])
    wait_until(lambda: world.world.steps == 1, what="the step to end")
    assert all(world.world.poses[u] == moves[u] for u in (0, 1)) and clock.stepping
    assert all(world.members[u].seq == seqs[u] + 1 and not world.members[u].acted for u in (0, 1))
    assert world.node.inbox.get(timeout=0) is None  # nothing was left for the main loop


def test_a_lockstep_step_times_out_on_a_silent_robot(world: WorldCore) -> None:
    world.s.action_timeout_s = 0.05
    clock = LockstepClock(world)
    clock.begin()
    assert clock.on_action(action(world, 0, legal_step(world, 0)))
    assert world.world.steps == 0  # robot 1 has not acted yet
    time.sleep(0.1)  # past the 0.05 s limit: the time running out is what is tested
    clock.advance()
    assert world.world.steps == 1 and world.rejected["timeout: no action within the limit"] == 1


def test_actions_outside_a_lockstep_step_are_queued_for_the_main_loop(
        world: WorldCore, robots: tuple[Node, Node]) -> None:
    LockstepClock(world)  # installed, but no step is in flight
    put_action(robots[1], world, 0, legal_step(world, 0))
    item = world.node.inbox.get(timeout=10)
    assert item is not None and item.tag == "action"
    assert world.world.steps == 0 and world.actions == {}


def test_realtime_actions_are_answered_on_the_subscriptions_thread(
        world: WorldCore, robots: tuple[Node, Node]) -> None:
    clock = RealtimeClock(world)
    clock.begin()
    seq0, step = world.members[0].seq, legal_step(world, 0)
    put_action(robots[1], world, 0, step)
    wait_until(lambda: world.members[0].seq == seq0 + 1, what="robot 0's next tick")
    assert world.world.poses[0] == step and world.actions == {} and clock.last_move > 0
    clock.stop()
    put_action(robots[1], world, 1, legal_step(world, 1))  # a stopped clock takes nothing on Zenoh's thread
    item = world.node.inbox.get(timeout=10)
    assert item is not None and item.tag == "action"


def test_a_dead_robot_leaves_the_run_when_its_token_vanishes(world: WorldCore) -> None:
    world.handle(Item("alive", m.key(RUN, "alive", "robot", 1), alive=False))
    assert [mem.robot for mem in world.live()] == [0] and world.events[-1]["event"] == "died"


def test_an_unknown_clock_is_refused() -> None:
    assert clock_type("lockstep") is LockstepClock and clock_type("realtime") is RealtimeClock
    with pytest.raises(ValueError, match="clock must be lockstep or realtime"):
        clock_type("sundial")


def test_state_saves_take_at_most_a_twentieth_of_the_time(world: WorldCore) -> None:
    saver = world.saver
    saver.every, saver.interval_s = 1, 0.0
    world.world.end_step()
    world.maybe_save()
    saver.wait()
    assert saver.saved_step == 1 and saver.cost_s > 0
    saver.cost_s = 1.0  # as if copying the state had held the run up for a second
    world.world.end_step()
    world.maybe_save()
    assert saver.saved_step == 1  # the next save waits 20 s
    saver.saved_at -= 20
    world.maybe_save()
    saver.wait()
    assert saver.saved_step == 2
    meta, arrays = read_state(saver.path, world.truth.shape)
    assert meta["members"][1]["pid"] == 1001 and int(arrays["steps"]) == 2


def test_a_saved_state_reads_back_and_a_foreign_one_is_refused(tmp_path: Path) -> None:
    saver = StateSaver(tmp_path / "sub" / "world_state.npz", 5, 0.0)
    assert not saver.due(4) and saver.due(5)
    poses = np.array([[1, 2], [3, 4]])
    saver.save(5, lambda: ({"map_shape": [10, 20], "events": []}, {"poses": poses}))
    poses[0, 0] = 99  # the saver copied the arrays: changing them now changes nothing saved
    saver.wait()
    meta, arrays = read_state(saver.path, (10, 20))
    assert meta["format"] == "fleet-world-state-v1" and np.array_equal(arrays["poses"], [[1, 2], [3, 4]])
    assert saver.saved_step == 5 and not saver.due(9)  # the next one is due 5 steps on
    assert not (tmp_path / "sub" / "world_state.tmp.npz").exists()
    with pytest.raises(MapError, match="not a world state for this map"):
        read_state(saver.path, (20, 10))
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(MapError, match="not a readable world state"):
        read_state(tmp_path / "bad.npz", (10, 20))


def test_no_view_is_built_without_a_watcher(world: WorldCore) -> None:
    """A fleet nobody watches pays nothing for views: none is built, however often the clock asks."""
    for _ in range(3):
        world.publish_view(force=True)
    assert world.views == 0


def test_views_carry_the_map_changes_poses_and_trails_and_are_throttled(
        world: WorldCore, robots: tuple[Node, Node]) -> None:
    """The first view holds the whole map, the next only the cells changed (and the trail since); at most one a
    ``VIEW_PERIOD_S``; a watcher's Feed rebuilds the world's map and poses from them."""
    from fleet.feed import Feed
    from fleet.world_core import VIEW_PERIOD_S

    _, watcher = robots
    feed = Feed(watcher, RUN)
    wait_until(lambda: world.node.matched(m.key(RUN, "world", "view")), what="the world seeing the watcher")
    first = m.decode(m.encode(world.view(time.monotonic())), m.View, shape=world.truth.shape)
    assert len(first.map) == world.truth.cells.size and not len(first.changed)
    assert [r.robot for r in first.robots] == [0, 1] and first.robots[0].trail == [world.world.poses[0]]
    world.apply(world.members[0], legal_step(world, 0))
    world.world.end_step()
    second = world.view(time.monotonic())
    assert not second.map and len(second.changed) and second.robots[0].trail == [world.world.poses[0]]
    assert second.robots[1].trail == [] and second.status.step == 1
    assert feed.fetch_map()  # the map as of the views built (not sent) above; sent views follow it
    world.publish_view()
    world.publish_view()  # within the period of the first: not built
    assert world.views == 3
    time.sleep(VIEW_PERIOD_S)
    world.apply(world.members[1], legal_step(world, 1))
    world.world.end_step()
    world.publish_view()
    assert world.views == 4

    def caught_up() -> bool:
        feed.poll()
        return feed.status is not None and feed.status.step == 2

    wait_until(caught_up, what="the watcher's Feed taking the world's view")
    assert np.array_equal(feed.map, world.world.fused) and feed.poses == {0: world.world.poses[0],
                                                                          1: world.world.poses[1]}
    assert feed.new_trail[1] == [world.world.poses[1]]


def test_a_feed_counts_and_drops_malformed_views(robots: tuple[Node, Node]) -> None:
    """Garbage and views that do not fit the watcher's map are counted, never fatal."""
    from fleet.feed import Feed

    sender, watcher = robots
    feed = Feed(watcher, RUN)
    feed.map = np.full((5, 5), 2, np.uint8)
    bad_shape = m.View(shape=(6, 6), status=m.Status(1, 0.1, 1.0, [0], 1.0), changed=m.Cells.empty())
    key = m.key(RUN, "world", "view")
    wait_until(lambda: sender.matched(key), what="the watcher's subscription")
    for raw in (b"\x00garbage", m.encode(bad_shape), m.encode(m.Control("stop"))):
        sender.put_raw(key, raw, must_arrive=True)

    def counted() -> bool:
        feed.poll()
        return feed.rejected == 3

    wait_until(counted, what="three rejected views")
    assert feed.status is None and feed.poses == {}
