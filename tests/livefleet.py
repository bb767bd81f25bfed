"""A stand-in world for the live-bridge tests: the map queryable and the world's views of one robot over real Zenoh."""

from __future__ import annotations

import threading

import numpy as np

from fleet import messages as msg
from fleet.transport import Node, free_port, make_config
from world.grid import FREE, OCCUPIED, UNKNOWN

RUN = "livetest"


def fake_map() -> np.ndarray:
    """A small map with all three states (rows top-down, as the project keeps them)."""
    cells = np.full((12, 20), UNKNOWN, np.uint8)
    cells[2:10, 2:15] = FREE
    cells[0, :] = OCCUPIED
    return cells


class FakeWorld:
    """A stand-in world on a loopback router: the map queryable and views of one robot walking a row."""

    def __init__(self) -> None:
        self.ep = f"tcp/127.0.0.1:{free_port()}"
        self.node = Node(make_config("router", listen=[self.ep]))
        self.cells = fake_map()
        self.node.serve(msg.key(RUN, "world", "map"),
                        lambda: msg.encode(msg.MapSnapshot(self.cells.shape, self.cells.tobytes(), 0)))
        self.node.token(msg.key(RUN, "alive", "robot", 0))
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        step = 0
        while not self.stop.is_set():
            step += 1
            cell = (5, 3 + step % 10)
            st = msg.Status(step, 0.5, float(step), [0], 0.1 * step)
            robot = msg.RobotView(0, cell, (5, 12), [cell], step)
            self.node.put(msg.key(RUN, "world", "view"),
                          msg.View(shape=self.cells.shape, status=st, changed=msg.Cells.empty(), robots=[robot]))
            self.stop.wait(0.05)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=5)
        self.node.close()
