"""The rejoin logic of :mod:`fleet.membership` and the world core that uses it, on real Zenoh sessions.

Robot 1's session is closed (its liveliness token vanishes, as when its link is cut past the lease)
and a new session for the same robot declares the token again and says hello (its link healed).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fleet import messages as m
from fleet.membership import Membership
from fleet.transport import Node, free_port, make_config
from fleet.world_core import WorldCore, WorldSettings

from .conftest import wait_until

RUN = "mb"


def hello(robot: int) -> m.Hello:
    """Robot ``robot``'s hello, as a robot process says it (greedy, its own pid)."""
    return m.Hello(robot, "greedy", False, None, 2000 + robot)


def test_a_hello_rejoins_only_a_member_out_of_the_run_whose_token_is_back() -> None:
    roster = Membership(RUN)
    cells = np.zeros(100, dtype=np.uint8)
    for u in (0, 1):
        roster.liveliness(u, True)
        roster.hello(hello(u), cells)
    for i, h in enumerate(roster.take()):
        roster.admit(h, i)
    alive = np.array([True, True])
    roster.hello(hello(1), cells, alive)  # a repeat from a member in the run: nothing
    assert not roster.rejoins and not roster.pending
    gone = roster.liveliness(1, False)
    assert gone is roster.members[1]
    alive[1] = False
    roster.hello(hello(1), cells, alive)  # a late hello from before the token vanished: not a rejoin
    assert not roster.rejoins and not roster.pending
    roster.liveliness(1, True)
    roster.hello(hello(1), cells, alive)
    roster.hello(hello(1), cells, alive)  # robots repeat their hello: queued once
    assert roster.rejoins == {1} and not roster.pending
    (back,) = roster.take_rejoins()
    assert (back.robot, back.index) == (1, 1) and back is gone and not roster.rejoins
    assert roster.ids() == [0, 1]  # no duplicate member


def test_a_member_whose_token_returns_is_put_back_between_steps_as_itself(tmp_path: Path, room_yaml: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with (Node(make_config("peer", listen=[endpoint])) as world_node,
          Node(make_config("client", connect=[endpoint])) as robot0):
        core = WorldCore(WorldSettings(RUN, str(room_yaml), 2, tmp_path, starts=[(60, 60), (150, 150)],
                                       startup_timeout_s=10.0), world_node)
        robot1 = Node(make_config("client", connect=[endpoint]))
        robot0.token(m.key(RUN, "alive", "robot", 0))
        robot1.token(m.key(RUN, "alive", "robot", 1))

        def pumped(predicate):
            def probe() -> bool:
                core.pump(0.05)
                return bool(predicate())
            return probe

        wait_until(pumped(lambda: core.roster.tokens >= {0, 1}), what="both tokens at the world")
        robot0.put(m.key(RUN, "robot", 0, "hello"), hello(0))
        robot1.put(m.key(RUN, "robot", 1, "hello"), hello(1))
        core.start()
        index = core.members[1].index
        robot1.close()  # its session is lost: the token vanishes
        wait_until(pumped(lambda: not core.world.alive[index]), what="robot 1 taken out of the run")
        assert [(e["event"], e["robot"]) for e in core.events] == [("died", 1)]
        assert [mem.robot for mem in core.live()] == [0]

        with Node(make_config("client", connect=[endpoint])) as again:
            again.subscribe(m.key(RUN, "robot", 1, "tick"), "tick")
            again.token(m.key(RUN, "alive", "robot", 1))
            wait_until(pumped(lambda: 1 in core.roster.tokens), what="robot 1's token back at the world")
            again.put(m.key(RUN, "robot", 1, "hello"), hello(1))
            wait_until(pumped(lambda: core.joining), what="robot 1 queued to rejoin")
            assert [mem.robot for mem in core.live()] == [0]  # not back in the middle of a step
            core.admit_joiners()  # between steps
            assert [(e["event"], e["robot"]) for e in core.events] == [("died", 1), ("rejoined", 1)]
            assert [mem.robot for mem in core.live()] == [0, 1] and core.members[1].index == index
            assert sorted(core.members) == [0, 1] and core.world.n == 2  # the same robot, no duplicate
            item = again.inbox.get(timeout=10.0)
            assert item is not None and item.tag == "tick"
            tick = m.decode(item.payload, m.Tick)
            assert tick.robot == 1 and tick.pose == core.world.poses[index] and not tick.done
