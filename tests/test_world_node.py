"""The world process's message handling, driven directly: a real WorldNode on a real Zenoh session."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from fleet import messages as m
from fleet.transport import Item, Node, free_port, make_config
from fleet.world_node import WorldNode, WorldSettings, _within
from world.grid import is_valid_move

RUN = "wn"


@pytest.fixture
def world(tmp_path: Path, room_yaml: Path):
    """A started two-robot world (both robots said hello); the test plays the robots."""
    node = Node(make_config("peer", listen=[f"tcp/127.0.0.1:{free_port()}"]))
    wn = WorldNode(WorldSettings(RUN, str(room_yaml), 2, tmp_path, starts=[(60, 60), (150, 150)]), node)
    for u in (0, 1):
        wn.tokens.add(u)
        key = m.key(RUN, "robot", u, "hello")
        wn._handle(Item("hello", key, m.encode(m.Hello(u, "greedy", False, None, 1000 + u))))
    wn.wait_for_robots()
    for mem in wn.live():
        wn.send_tick(mem)
    yield wn
    node.close()


def act(wn: WorldNode, robot: int, move, seq: int | None = None) -> None:
    mem = wn.members[robot]
    a = m.Action(mem.seq if seq is None else seq, robot, move, None, m.Cells.empty(), 0)
    wn._handle(Item("action", m.key(RUN, "robot", robot, "action"), m.encode(a)))


def legal_step(wn: WorldNode, robot: int) -> tuple[int, int]:
    r, c = wn.world.poses[wn.members[robot].index]
    return next((r + dr, c + dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1)
                if (dr or dc) and is_valid_move(wn.truth.free, (r, c), (r + dr, c + dc)))


def test_an_illegal_move_does_not_use_up_the_tick(world: WorldNode) -> None:
    r, c = world.world.poses[0]
    act(world, 0, (r + 40, c + 40))  # a sniffed tick answered with a jump, ahead of the robot's own answer
    assert world.rejected["action: illegal move"] == 1 and 0 not in world.actions
    step = legal_step(world, 0)
    act(world, 0, step)  # the robot's real answer is still taken
    assert world.actions[0].move == step
    act(world, 0, step)  # and only once
    assert world.rejected["action: stale or replayed"] == 1


def test_actions_with_a_wrong_sequence_or_forged_id_are_dropped(world: WorldNode) -> None:
    act(world, 1, legal_step(world, 1), seq=world.members[1].seq + 1)
    a = m.Action(world.members[0].seq, 0, legal_step(world, 0), None, m.Cells.empty(), 0)
    world._handle(Item("action", m.key(RUN, "robot", 1, "action"), m.encode(a)))
    assert world.actions == {}
    assert world.rejected["action: stale or replayed"] == 1 and world.rejected["action: forged robot id"] == 1


def test_realtime_answers_each_action_at_once(world: WorldNode) -> None:
    seq0 = world.members[0].seq
    step = legal_step(world, 0)
    act(world, 0, step)
    world._answer_actions()
    assert world.world.poses[0] == step and world.members[0].seq == seq0 + 1 and world.actions == {}


def test_within_is_a_subset_test_on_a_sorted_set() -> None:
    served = np.array([3, 8, 9, 20])
    assert _within(np.zeros(0, np.int64), served) and _within(np.array([20, 3]), served)
    assert not _within(np.array([4]), served) and not _within(np.array([21]), served)
    assert not _within(np.array([1]), np.zeros(0, np.int64))


def test_a_lockstep_step_ends_on_zenohs_thread_when_the_last_action_comes(world: WorldNode) -> None:
    """Actions taken by the direct handler move each robot as it acts; the last one ends the step
    and sends the next ticks, with no help from the main loop."""
    world._begin_step()
    seqs = {u: world.members[u].seq for u in (0, 1)}
    moves = {u: legal_step(world, u) for u in (0, 1)}
    for u in (0, 1):
        a = m.Action(world.members[u].seq, u, moves[u], None, m.Cells.empty(), 0)
        assert world._action_direct(Item("action", m.key(RUN, "robot", u, "action"), m.encode(a)))
        assert world.world.poses[u] == moves[u]
    assert world.world.steps == 1 and world.stepping
    assert all(world.members[u].seq == seqs[u] + 1 and not world.members[u].acted for u in (0, 1))


def test_a_lockstep_step_times_out_on_a_silent_robot(world: WorldNode) -> None:
    world.s.action_timeout_s = 0.05
    world._begin_step()
    a = m.Action(world.members[0].seq, 0, legal_step(world, 0), None, m.Cells.empty(), 0)
    world._action_direct(Item("action", m.key(RUN, "robot", 0, "action"), m.encode(a)))
    assert world.world.steps == 0  # robot 1 has not acted yet
    time.sleep(0.1)  # past the 0.05 s limit: the time running out is what is tested
    world._advance()
    assert world.world.steps == 1 and world.rejected["timeout: no action within the limit"] == 1


def test_actions_outside_a_lockstep_step_are_queued_for_the_main_loop(world: WorldNode) -> None:
    a = m.Action(world.members[0].seq, 0, legal_step(world, 0), None, m.Cells.empty(), 0)
    assert not world._action_direct(Item("action", m.key(RUN, "robot", 0, "action"), m.encode(a)))
    assert world.world.steps == 0 and world.actions == {}


def test_realtime_actions_are_answered_on_the_subscriptions_thread(world: WorldNode) -> None:
    world.answering = True
    seq0, step = world.members[0].seq, legal_step(world, 0)
    a = m.Action(seq0, 0, step, None, m.Cells.empty(), 0)
    assert world._action_direct(Item("action", m.key(RUN, "robot", 0, "action"), m.encode(a)))
    assert world.world.poses[0] == step and world.members[0].seq == seq0 + 1 and world.actions == {}


def test_state_saves_take_at_most_a_twentieth_of_the_time(world: WorldNode) -> None:
    world.s.state_every, world.s.state_interval_s = 1, 0.0
    world.world.end_step()
    world.maybe_save()
    world.wait_saved()
    assert world.saved_step == 1 and world.save_cost_s > 0
    world.save_cost_s = 1.0  # as if copying the state had held the run up for a second
    world.world.end_step()
    world.maybe_save()
    assert world.saved_step == 1  # the next save waits 20 s
    world.saved_at -= 20
    world.maybe_save()
    world.wait_saved()
    assert world.saved_step == 2
