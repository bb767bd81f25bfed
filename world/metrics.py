"""Exploration metrics exactly as the seed paper defines them.

- coverage = known explorable cells / explorable cells (explorable: ground truth free
  or occupied); a cell is known once any robot's sensor saw it;
- D = summed travel distance of all robots; D90 / D98 = D when coverage first
  reaches 90% / 98%;
- overlap S_o (Eq. 6) = (sum over robots of the cells each one observed itself
  - cells observed by anyone) / cells observed by anyone;
- Explore-Bench's figure: robot 0's move count when coverage reaches 90% / 98%.
"""

from __future__ import annotations

import numpy as np

from world._native import observe

THRESHOLDS = (0.90, 0.98)


class MetricsTracker:
    """Accumulates per-robot observations and distances, and the coverage curve."""

    def __init__(self, n_robots: int, n_explorable: int, n_cells: int, resolution: float = 0.1) -> None:
        if n_explorable <= 0:
            raise ValueError("a map needs at least one explorable cell")
        self.n = n_robots
        self.n_explorable = n_explorable
        self.resolution = resolution
        self._seen_self = np.zeros((n_robots, n_cells), dtype=bool)
        self._seen_any = np.zeros(n_cells, dtype=bool)
        self.cells_observed = np.zeros(n_robots, dtype=np.int64)
        self.known = 0
        self.distance = np.zeros(n_robots)
        self.moves = np.zeros(n_robots, dtype=np.int64)
        self.curve: list[tuple[int, float, float]] = []
        self.reached: dict[float, dict[str, float]] = {}

    def observe(self, u: int, flat: np.ndarray) -> None:
        """Robot ``u``'s sensor saw the cells ``flat`` (flat indices, each once)."""
        self.credit(u, *observe(np.asarray(flat, dtype=np.int64), self._seen_self[u], self._seen_any))

    def masks(self) -> tuple[np.ndarray, np.ndarray]:
        """The flags behind the counts: (robots, cells) observed by each robot, (cells,) by anyone (the world's
        sensing kernel sets them in place and reports the counts to :meth:`credit`)."""
        return self._seen_self, self._seen_any

    def credit(self, u: int, own: int, anyone: int) -> None:
        """Robot ``u`` observed ``own`` cells new to itself, ``anyone`` of them new to everyone (flags already set)."""
        self.cells_observed[u] += own
        self.known += anyone

    def add_robot(self) -> None:
        """Room for one more robot (a robot joining a running fleet)."""
        self.n += 1
        self._seen_self = np.concatenate([self._seen_self, np.zeros((1, self._seen_any.size), dtype=bool)])
        self.cells_observed = np.append(self.cells_observed, 0)
        self.distance = np.append(self.distance, 0.0)
        self.moves = np.append(self.moves, 0)

    def add_distance(self, u: int, length: float) -> None:
        self.distance[u] += length
        self.moves[u] += 1

    @property
    def coverage(self) -> float:
        return self.known / self.n_explorable

    @property
    def total_distance(self) -> float:
        return float(self.distance.sum())

    @property
    def overlap(self) -> float:
        """S_o of Eq. (6)."""
        return float((self.cells_observed.sum() - self.known) / self.known) if self.known else 0.0

    def record(self, step: int) -> None:
        """Append the curve point of ``step`` and note the first time each threshold is reached."""
        self.record_point(step, self.total_distance, self.known, int(self.cells_observed.sum()), int(self.moves[0]))

    def record_point(self, step: int, distance: float, known: int, observed: int, robot0_moves: int) -> None:
        """:meth:`record` from the counts as they were at ``step`` (the world's walk kernel keeps them per step):
        the summed distance, the known cells, the cells observed summed over robots, robot 0's moves."""
        cov = known / self.n_explorable
        self.curve.append((step, distance, cov))
        for th in THRESHOLDS:
            if th not in self.reached and cov >= th:
                self.reached[th] = {"distance": distance, "step": step, "robot0_moves": robot0_moves,
                                    "overlap": (observed - known) / known if known else 0.0}

    def state(self) -> dict[str, np.ndarray]:
        """Everything needed to continue counting, as plain arrays (see :meth:`restore`)."""
        reached = np.array([[th, v["distance"], v["step"], v["robot0_moves"], v["overlap"]]
                            for th, v in sorted(self.reached.items())], dtype=np.float64).reshape(-1, 5)
        return {"m_seen_self": np.packbits(self._seen_self, axis=1), "m_seen_any": np.packbits(self._seen_any),
                "m_cells_observed": self.cells_observed, "m_known": np.array(self.known),
                "m_distance": self.distance, "m_moves": self.moves,
                "m_curve": np.asarray(self.curve, dtype=np.float64).reshape(-1, 3), "m_reached": reached}

    def restore(self, a: dict[str, np.ndarray]) -> None:
        """Continue from :meth:`state` (the tracker must have been made for the same map and robot count)."""
        cells = self._seen_any.size
        self._seen_self = np.unpackbits(a["m_seen_self"], axis=1, count=cells).astype(bool)
        self._seen_any = np.unpackbits(a["m_seen_any"], count=cells).astype(bool)
        self.n = self._seen_self.shape[0]
        self.cells_observed = a["m_cells_observed"].astype(np.int64)
        self.known = int(a["m_known"])
        self.distance = a["m_distance"].astype(np.float64)
        self.moves = a["m_moves"].astype(np.int64)
        self.curve = [(int(s), float(d), float(c)) for s, d, c in a["m_curve"]]
        self.reached = {float(th): {"distance": float(d), "step": int(st), "robot0_moves": int(m0), "overlap": float(o)}
                        for th, d, st, m0, o in a["m_reached"]}

    def observed_mask(self, u: int) -> np.ndarray:
        """Flat mask of the cells robot ``u`` observed itself."""
        return self._seen_self[u]

    def summary(self) -> dict:
        """JSON-ready metrics; distances in cells, ``*_m`` in metres."""
        res = self.resolution

        def at(th: float, key: str) -> float | None:
            return self.reached[th][key] if th in self.reached else None

        d90, d98 = at(0.90, "distance"), at(0.98, "distance")
        return {
            "coverage": self.coverage,
            "d90": d90,
            "d98": d98,
            "d90_m": None if d90 is None else d90 * res,
            "d98_m": None if d98 is None else d98 * res,
            "distance": self.total_distance,
            "distance_m": self.total_distance * res,
            "overlap": self.overlap,
            "overlap_at_98": at(0.98, "overlap"),
            "steps_to_90": at(0.90, "step"),
            "steps_to_98": at(0.98, "step"),
            "explore_bench_robot0_moves_90": at(0.90, "robot0_moves"),
            "explore_bench_robot0_moves_98": at(0.98, "robot0_moves"),
            "explorable_cells": self.n_explorable,
            "known_cells": self.known,
            "robots": [
                {"id": u, "path_length": float(self.distance[u]), "path_length_m": float(self.distance[u]) * res,
                 "moves": int(self.moves[u]), "cells_observed": int(self.cells_observed[u])}
                for u in range(self.n)
            ],
        }
