"""Who is in a world's run: the robots admitted, the hellos waiting to join, the liveliness tokens alive.

The world process keeps one :class:`Membership`. It knows robots by id and by world index and
decides whether a hello may join; it knows nothing of the world's maps or clocks (the world's
``alive`` array is passed in where it matters).
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass, field

import numpy as np

from fleet import messages as msg


@dataclass
class Member:
    """A robot process as the world sees it."""

    robot: int
    index: int
    policy: str
    uses_shared: bool
    pid: int
    tick_key: str
    served: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    # Sequence number of the last tick sent; the robot answers it once. It starts at a random
    # value so that a third party cannot blindly inject an action that would be accepted.
    seq: int = field(default_factory=lambda: secrets.randbits(48))
    acted: bool = True
    last_action: msg.Action | None = None


def within(cells: np.ndarray, served: np.ndarray) -> bool:
    """Whether every cell index in ``cells`` is in ``served`` (sorted): a search, not a set operation."""
    if not cells.size:
        return True
    if not served.size:
        return False
    pos = np.minimum(np.searchsorted(served, cells), served.size - 1)
    return bool((served[pos] == cells).all())


class Membership:
    """The run's robots by id and by world index, the hellos not yet admitted, and the live tokens."""

    def __init__(self, run: str) -> None:
        self.run = run
        self.members: dict[int, Member] = {}
        self.by_index: dict[int, Member] = {}
        self.pending: list[msg.Hello] = []  # hellos of robots that join at the next chance
        self.rejoins: set[int] = set()  # members gone from the run (token vanished) whose hello came again
        self.tokens: set[int] = set()  # robot ids whose liveliness token is alive
        self.early_hellos = 0  # hellos that came before their robot's liveliness token (ignored)

    def hello(self, hello: msg.Hello, cells: np.ndarray, alive: np.ndarray | None = None) -> None:
        """A robot's hello (its id already checked against its key): queued to join, or ignored if it
        is a repeat or early; a start cell that is not free in ``cells`` (the ground truth) is refused.

        A member that is gone from the run (``alive`` by world index) and whose token is back (its link
        healed after a partition) is queued to rejoin as itself: same id, same world index and map.
        """
        m = self.members.get(hello.robot)
        if m is not None and alive is not None and not alive[m.index] and hello.robot in self.tokens:
            self.rejoins.add(hello.robot)
            return
        if m is not None or any(h.robot == hello.robot for h in self.pending):
            return  # robots repeat their hello until the first tick
        if hello.robot not in self.tokens:
            # A robot declares its liveliness token before it says hello and repeats the hello
            # until its first tick, so a hello without a token is early (the token's news is
            # still on its way: not an error) or not from a robot process. Either way: not yet.
            self.early_hellos += 1
            return
        if hello.start is not None and cells[hello.start] != 0:
            raise msg.MessageError("hello with a start cell that is not free", msg.ErrorCode.ILLEGAL_MOVE)
        self.pending.append(hello)

    def liveliness(self, robot: int, alive: bool) -> Member | None:
        """A robot's token appeared or vanished; the member it belonged to when it vanished, if any."""
        if alive:
            self.tokens.add(robot)
            return None
        self.tokens.discard(robot)
        self.rejoins.discard(robot)
        self.pending = [h for h in self.pending if h.robot != robot]
        return self.members.get(robot)

    def ready(self, wanted: set[int]) -> bool:
        """Whether every robot in ``wanted`` said hello."""
        return wanted <= {h.robot for h in self.pending}

    def take_rejoins(self) -> list[Member]:
        """The members queued to rejoin, in id order, taken off the queue."""
        taken = [self.members[r] for r in sorted(self.rejoins)]
        self.rejoins.clear()
        return taken

    def take(self, wanted: set[int] | None = None) -> list[msg.Hello]:
        """The waiting hellos of ``wanted`` robots (default: all), in id order for a set, taken off the queue."""
        if wanted is None:
            taken, self.pending = self.pending, []
            return taken
        taken = sorted((h for h in self.pending if h.robot in wanted), key=lambda h: h.robot)
        self.pending = [h for h in self.pending if h.robot not in wanted]
        return taken

    def admit(self, hello: msg.Hello, index: int) -> Member:
        """Make the robot of ``hello`` the member at world index ``index``."""
        m = Member(hello.robot, index, hello.policy, hello.uses_shared, hello.pid,
                   msg.key(self.run, "robot", hello.robot, "tick"))
        self.members[hello.robot] = m
        self.by_index[index] = m
        return m

    def live(self, alive: np.ndarray) -> list[Member]:
        """The members whose robot is alive in the world (``alive`` by world index), in index order."""
        return [self.by_index[i] for i in np.flatnonzero(alive)]

    def ids(self) -> list[int]:
        """Every robot id in the run, admitted or waiting (for ``fleet join`` to pick a new one)."""
        return sorted(set(self.members) | {h.robot for h in self.pending})

    def state(self) -> list[dict]:
        """The members as plain dicts (for a saved world state)."""
        return [{"robot": m.robot, "index": m.index, "policy": m.policy, "uses_shared": m.uses_shared, "pid": m.pid}
                for m in self.members.values()]

    def restore(self, members: list[dict]) -> None:
        """Admit the members of a saved world state (see :meth:`state`)."""
        for d in members:
            self.admit(msg.Hello(d["robot"], d["policy"], d["uses_shared"], None, d["pid"]), d["index"])
