"""The world's two clocks: when robots are asked to act, when they move and when a world step ends.

- :class:`LockstepClock`: one world step when every live robot has acted, exactly as the
  in-process explorer (same map, seed and policy give the same trajectories and metrics).
  Robots whose policy reads teammates' goals act one after another in id order, each seeing
  the goals claimed before it; others act in parallel.
- :class:`RealtimeClock`: every robot moves at its own pace; the world answers each action at
  once and fuses maps every ``fusion_period`` world ticks of ``tick_s`` seconds.

A clock drives a :class:`~fleet.world_core.WorldCore` through its public methods and owns its
own state. Actions are taken on their subscription's thread (:meth:`on_action`, installed as
the core's action handler) while the clock runs; the clock's loop handles everything else.
Both hold the core's lock while they touch the run.
"""

from __future__ import annotations

import time

from fleet.transport import Item
from fleet.world_core import WorldCore


class LockstepClock:
    """One world step when every live robot has acted (or the action timeout passed)."""

    def __init__(self, core: WorldCore) -> None:
        self.core = core
        self.stepping = False  # a step is in flight: its actions are taken on their subscription's thread
        self.end_reason = ""  # why the run ended, once it has
        self.ordered = False  # this step's robots act one after another in id order
        self.to_ask: list[int] = []  # robots not asked yet in this step (ordered: in id order)
        self.awaited: set[int] = set()  # robots asked in this step
        self.applied: set[int] = set()  # robots whose action this step has moved
        self.moved = False  # whether any robot moved in this step
        self.deadline = 0.0  # monotonic time by which the robots asked last must have acted
        core.set_action_handler(self.on_action)

    def run(self) -> str:
        """Step until the run ends; why it ended.

        The step that the last action completes ends, and the next one starts, on the action's
        subscription's thread (:meth:`on_action`) without waking this thread. This loop handles
        everything else (deaths, joins, stop) and the action timeout.
        """
        core = self.core
        with core.lock:
            self.begin()
        while not self.end_reason:
            core.pump(0.05)
            with core.lock:
                self.advance()
        return self.end_reason

    def on_action(self, item: Item) -> bool:
        """An action on its subscription's thread: taken, and the step advanced, while a step is in
        flight; ``False`` (queued for the loop) otherwise."""
        core = self.core
        with core.lock:
            if not self.stepping:
                return False
            core.handle(item)
            self.advance()
            if self.end_reason:
                core.wake()  # the loop returns the reason
        return True

    def begin(self) -> None:
        """Start a step: admit joiners and send the ticks (all at once, or the first of an ordered round)."""
        core = self.core
        if reason := core.finished():
            self.end_reason = reason
            return
        core.admit_joiners()
        live = core.live()
        core.actions.clear()
        self.applied, self.moved = set(), False
        # Robots whose policy reads teammates' goals act one after another in id order, each seeing
        # the goals claimed before it; the others act in parallel.
        self.ordered = any(m.uses_shared for m in live)
        self.to_ask = [m.robot for m in live]
        self.awaited = set()
        self.stepping = True
        self._ask(self.to_ask[:1] if self.ordered else self.to_ask)

    def _ask(self, robots: list[int]) -> None:
        """Send ``robots`` their ticks and wait for them until the action timeout."""
        core = self.core
        self.to_ask = [r for r in self.to_ask if r not in robots]
        self.awaited |= set(robots)
        self.deadline = time.monotonic() + core.s.action_timeout_s
        core.send_ticks([core.members[r] for r in robots])

    def advance(self) -> None:
        """Move robots whose actions came; when nobody is awaited any more, end the step and start the next.

        In parallel mode each robot moves as soon as its action comes: a move changes only its
        own robot's pose, map and counts, so the step ends exactly as if the moves were made in
        id order after the last action, while the world works as the others decide.
        """
        if not self.stepping:
            return
        core = self.core
        w = core.world
        actions = core.actions
        if not self.ordered:
            for rid, a in actions.items():
                m = core.members[rid]
                if rid not in self.applied and w.alive[m.index]:
                    self.applied.add(rid)
                    self.moved |= core.apply(m, a.move)
        waiting = [r for r in self.awaited if r not in actions and w.alive[core.members[r].index]]
        if waiting and not core.stop_reason:
            if time.monotonic() <= self.deadline:
                return
            core.rejected["timeout: no action within the limit"] += len(waiting)
        if self.ordered and self.to_ask and not core.stop_reason:
            self._ask(self.to_ask[:1])
            return
        if self.ordered:
            for m in sorted(core.live(), key=lambda m: m.index):
                a = actions.get(m.robot)
                self.moved |= core.apply(m, a.move if a else None)
        self.stepping = False
        # A robot that stayed by choice decides again next step (as agents.explore does): the run goes on.
        staying = not self.moved and any(a.staying for r, a in actions.items()
                                         if r in core.members and w.alive[core.members[r].index])
        if not self.moved and not staying:
            if core.joining:
                self.begin()
            else:
                self.end_reason = core.finished() or "no_reachable_frontier"
            return
        w.end_step()
        self.begin()  # the next ticks first: saving, status and the bag can wait while the robots decide
        core.maybe_save()
        core.status()
        core.publish_view()
        core.record()

    def stop(self) -> None:
        """Take no more actions on their subscription's thread (the run is over)."""
        with self.core.lock:
            self.stepping = False


class RealtimeClock:
    """Every robot at its own pace: each action answered at once, maps fused every ``tick_s``."""

    def __init__(self, core: WorldCore) -> None:
        self.core = core
        self.answering = False  # actions are answered on their subscription's thread
        self.last_move = 0.0  # when a robot last moved (a fleet that stopped moving is done)
        core.set_action_handler(self.on_action)

    def run(self) -> str:
        """Answer robots and end a world step every ``tick_s`` until the run ends; why it ended."""
        core = self.core
        w = core.world
        tick_s = core.s.tick_s
        self.begin()
        next_step = time.monotonic() + tick_s
        self.last_move = time.monotonic()
        while True:
            with core.lock:
                if reason := core.finished():
                    return reason
            core.pump(max(0.0, next_step - time.monotonic()), self.answer)
            if time.monotonic() < next_step:
                continue
            next_step += tick_s
            with core.lock:
                w.end_step()
                core.maybe_save()
                core.admit_joiners()
                core.status()
                core.publish_view()
                core.record()
                idle = all(m.last_action is not None and m.last_action.move is None for m in core.live())
                quiet_s = time.monotonic() - self.last_move
                if idle and quiet_s > max(1.0, 20 * tick_s) and not core.joining:
                    return "no_reachable_frontier"

    def begin(self) -> None:
        """Send every live robot its first tick and start answering actions as they come."""
        core = self.core
        with core.lock:
            core.send_ticks(core.live())
            self.answering = True

    def on_action(self, item: Item) -> bool:
        """An action on its subscription's thread: answered at once while the clock runs; ``False``
        (queued) before."""
        core = self.core
        with core.lock:
            if not self.answering:
                return False
            core.handle(item)
            self.answer()
        return True

    def answer(self) -> None:
        """Move each robot that acted and send it its next tick, at once."""
        core = self.core
        while core.actions:
            rid, a = core.actions.popitem()
            m = core.members[rid]
            if not core.world.alive[m.index]:
                continue
            if core.apply(m, a.move):
                self.last_move = time.monotonic()
            core.send_tick(m)

    def stop(self) -> None:
        """Take no more actions on their subscription's thread (the run is over)."""
        with self.core.lock:
            self.answering = False


Clock = LockstepClock | RealtimeClock
CLOCKS: dict[str, type[Clock]] = {"lockstep": LockstepClock, "realtime": RealtimeClock}


def clock_type(name: str) -> type[Clock]:
    """The clock class called ``name`` (``lockstep`` or ``realtime``)."""
    try:
        return CLOCKS[name]
    except KeyError:
        raise ValueError(f"clock must be lockstep or realtime, got {name!r}") from None
