"""What a watcher knows of a running fleet, built only from its Zenoh messages.

:class:`Feed` fetches the fused map once (the world's queryable), then follows the world's views (map
changes, poses, trails, goals and status, at most ten a second: :class:`fleet.messages.View`) and the
robots' liveliness tokens. It does not subscribe to the robots' actions: a watcher would then receive
(and decode, on the cores the fleet runs on) every robot's every action, and the world builds a view
only while someone subscribes to it.
The web dashboard (:mod:`fleet.dashboard`) and the live ROS 2 / Foxglove bridge
(:mod:`fleet.live`) both draw from one; it lives apart from both so that neither imports
the other's module for it.
"""

from __future__ import annotations

import base64
import time

import numpy as np

from agents.frontiers import detect_frontiers
from fleet import messages as msg
from fleet.transport import Node


class Feed:
    """What the dashboard knows of the fleet, built only from Zenoh messages."""

    def __init__(self, node: Node, run: str) -> None:
        self.node, self.run = node, run
        self.map: np.ndarray | None = None
        self.changed: list[np.ndarray] = []
        self.poses: dict[int, tuple[int, int]] = {}
        self.goals: dict[int, tuple[int, int] | None] = {}
        self.new_trail: dict[int, list[tuple[int, int]]] = {}
        self.alive: set[int] = set()
        self.totals: dict[int, int] = {}  # actions the world took from each robot, as of the last view
        self.rate_base: dict[int, int] = {}  # the same at the start of the rate window
        self.rates: dict[int, float] = {}
        self.rate_t = time.monotonic()
        self.status: msg.Status | None = None
        self.events: list[dict] = []
        self.frontiers: list[list[int]] = []
        self.frontier_t = 0.0
        self.rejected = 0
        node.subscribe(msg.key(run, "world", "view"), "view")
        node.watch_liveliness(msg.key(run, "alive", "robot", "*"), "alive")

    def fetch_map(self) -> bool:
        raw = self.node.query(msg.key(self.run, "world", "map"), timeout=2.0)
        if raw is None:
            return False
        snap = msg.decode(raw, msg.MapSnapshot)
        self.map = np.frombuffer(snap.cells, dtype=np.uint8).reshape(snap.shape).copy()
        return True

    def poll(self) -> None:
        """Apply everything that arrived."""
        while (item := self.node.inbox.get(timeout=0)) is not None:
            try:
                if item.tag == "view":
                    shape = None if self.map is None else self.map.shape
                    self._on_view(msg.decode(item.payload, msg.View, shape=shape,
                                             n_cells=None if shape is None else self.map.size))
                elif item.tag == "alive":
                    rid = msg.key_id(item.key, "alive/robot")
                    (self.alive.add if item.alive else self.alive.discard)(rid)
                    self.events.append({"t": round(time.monotonic(), 2), "robot": rid,
                                        "event": "up" if item.alive else "gone"})
            except (msg.MessageError, ValueError):
                self.rejected += 1
        now = time.monotonic()
        if now - self.rate_t >= 1.0:
            self.rates = {r: (n - self.rate_base.get(r, n)) / (now - self.rate_t) for r, n in self.totals.items()}
            self.rate_base, self.rate_t = dict(self.totals), now

    def _on_view(self, v: msg.View) -> None:
        """Take a view: its status, map cells (or whole map), and each robot's pose, goal and new trail cells."""
        self.status = v.status
        if self.map is not None:
            flat = self.map.reshape(-1)
            if v.map:
                new = np.frombuffer(v.map, np.uint8)
                fresh = np.flatnonzero(flat != new)
                flat[:] = new
            else:
                fresh = v.changed.index[flat[v.changed.index] != v.changed.state]
                flat[v.changed.index] = v.changed.state
            if fresh.size:
                self.changed.append(fresh)
        for r in v.robots:
            self.poses[r.robot] = r.pose
            self.goals[r.robot] = r.goal
            self.totals[r.robot] = r.actions
            if r.trail:
                self.new_trail.setdefault(r.robot, []).extend(r.trail)

    def init_frame(self) -> dict:
        h, w = self.map.shape
        return {"type": "init", "run": self.run, "shape": [h, w], "map": base64.b64encode(self.map.tobytes()).decode()}

    def update_frame(self) -> dict:
        """What changed since the last update (the cells as flat indices and states)."""
        cells = np.unique(np.concatenate(self.changed)) if self.changed else np.zeros(0, np.int64)
        self.changed = []
        now = time.monotonic()
        if self.map is not None and now - self.frontier_t > 1.0:
            fr = detect_frontiers(self.map)
            self.frontiers = [[int(r), int(c), int(n)] for (r, c), n in zip(fr.representatives, fr.sizes, strict=True)]
            self.frontier_t = now
        trail, self.new_trail = self.new_trail, {}
        st = self.status
        return {"type": "update", "cells": cells.tolist(),
                "states": self.map.reshape(-1)[cells].tolist() if self.map is not None else [],
                "robots": [{"id": r, "pose": list(p), "goal": None if self.goals.get(r) is None else
                            list(self.goals[r]), "alive": r in self.alive, "rate": round(self.rates.get(r, 0.0), 1),
                            "trail": [list(c) for c in trail.get(r, [])]} for r, p in sorted(self.poses.items())],
                "frontiers": self.frontiers,
                "status": None if st is None else {"step": st.step, "coverage": st.coverage,
                                                    "distance": st.distance, "elapsed_s": st.elapsed_s,
                                                    "done": st.done, "reason": st.reason, "alive": st.alive},
                "events": self.events[-20:]}
