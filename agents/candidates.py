"""Candidate frontiers and their per-candidate features: what the ``scorer`` actor sees (numpy only).

For one robot: the ``k_max`` reachable frontier clusters nearest by path cost (from a
:class:`~agents.navigation.Surveyor`, as :class:`~agents.policies.cost_function.CostFunction`
searches), each described by a fixed-width, map-agnostic vector (``FEATURES``), with a mask for
the padding rows. Distances are in sensor ranges, counts in fractions, so the same vector means
the same thing on any map, for any number of frontiers and teammates.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from agents.frontiers import disk_cells, unknown_within
from agents.navigation import Surveyor
from agents.observation import bearing
from world.grid import Cell
from world.sensor import DEFAULT_RANGE

K_MAX = 12  # candidates per decision
FAR = 10.0  # distance feature (in sensor ranges) when there is no teammate / claimed goal, and its cap
FEATURES = ("cost", "info", "log_size", "cos_bearing", "sin_bearing", "mate_dist", "claim_dist", "overlap",
            "extra_cost")
N_FEATURES = len(FEATURES)


@dataclass(frozen=True)
class Candidates:
    """``features`` (K, N_FEATURES) float32, ``mask`` (K,) True for real rows, ``goals`` (K, 2) goal cells
    (the cluster's nearest cell; padding rows -1); real rows come first, nearest first. K is ``k_max``, or
    ``k_max + 1`` with a *stay* row (``stay``), the last one: choosing it keeps the robot where it is.
    ``paths``: the path to each real frontier row's goal, from the same search (filled by :func:`observe`)."""

    features: np.ndarray
    mask: np.ndarray
    goals: np.ndarray
    paths: tuple[np.ndarray, ...] = ()
    stay: bool = False

    @property
    def count(self) -> int:
        """Real frontier rows (the stay row not counted)."""
        return int(self.mask[: self.frontier_rows].sum())

    @property
    def frontier_rows(self) -> int:
        return len(self.mask) - int(self.stay)

    def is_stay(self, k: int) -> bool:
        """Whether row ``k`` is the stay row."""
        return self.stay and k == len(self.mask) - 1


def candidate_rows(k_max: int, stay_cost: float) -> int:
    """Rows of a candidate set: ``k_max`` frontier rows, and the stay row when ``stay_cost`` > 0."""
    return k_max + int(stay_cost > 0)


def candidate_set(sv: Surveyor, teammates: list[Cell], claimed: list[Cell], k_max: int = K_MAX,
                  sensor_range: int = DEFAULT_RANGE, stay_cost: float = 0.0) -> Candidates:
    """The ``k_max`` nearest reachable clusters of ``sv`` (ties: lowest cluster id) and their features.

    Features, per candidate with goal g (its nearest cell), path cost d, R = ``sensor_range``:
    d / R; unknown cells within R of g / cells of that disk; log(1 + cluster size) / 5; cos and sin
    of the bearing from the robot to g; distance from g to the nearest teammate pose and to the
    nearest claimed goal / R (``FAR`` when none, capped there); Burgard's overlap of g with the
    claimed goals (the cost function's proximity term); (d - least d) / R.

    ``stay_cost`` > 0 adds the stay row (see :func:`stay_row`), real while a teammate has claimed a goal.
    """
    s = sv.nearest(k_max)
    stay = stay_cost > 0
    rows = candidate_rows(k_max, stay_cost)
    feats = np.zeros((rows, N_FEATURES), np.float32)
    mask = np.zeros(rows, bool)
    goals = np.full((rows, 2), -1, np.int64)
    if len(s) == 0:
        return Candidates(feats, mask, goals, stay=stay)
    pick = np.argsort(s.cluster_cost, kind="stable")[:k_max]
    w = s.known.shape[1]
    g = np.stack([s.cluster_goal[pick] // w, s.cluster_goal[pick] % w], axis=1)
    cost = s.cluster_cost[pick]
    r = float(sensor_range)
    k = len(pick)
    ang = bearing(sv.pose, g)
    f = feats[:k]
    f[:, 0] = cost / r
    f[:, 1] = unknown_within(s.known, g, sensor_range) / disk_cells(sensor_range)
    f[:, 2] = np.log1p(s.frontiers.sizes[pick]) / 5.0
    f[:, 3], f[:, 4] = np.cos(ang), np.sin(ang)
    f[:, 5] = _nearest(g, teammates) / r
    f[:, 6] = _nearest(g, claimed) / r
    np.minimum(f[:, 5:7], FAR, out=f[:, 5:7])
    if claimed:  # Burgard's overlap, as agents.policies.coordinated.visibility_loss (not imported: no cycle)
        d = np.linalg.norm(g[:, None, :] - np.asarray(claimed, float)[None, :, :], axis=2)
        f[:, 7] = np.clip(1.0 - d / r, 0.0, None).sum(axis=1)
    f[:, 8] = (cost - cost.min()) / r
    mask[:k] = True
    goals[:k] = g
    if stay:
        feats[-1] = stay_row(sv.pose, teammates, claimed, stay_cost, sensor_range)
        mask[-1] = bool(claimed)
        goals[-1] = sv.pose
    return Candidates(feats, mask, goals, stay=stay)


def stay_row(pose: Cell, teammates: list[Cell], claimed: list[Cell], stay_cost: float,
             sensor_range: int = DEFAULT_RANGE) -> np.ndarray:
    """The stay option's features: as a frontier ``stay_cost`` cells away that would reveal nothing (so a
    linear prior whose cost weight is -1 scores it -stay_cost / R: the robot stays when every frontier costs
    more), with no size or bearing (0, which no real row has) and the teammates' distances from the pose.

    Staying is offered only while a teammate has claimed a goal, so some robot always explores; it lets a
    robot leave a frontier that a teammate nearer to it is already heading for, instead of both driving there.
    """
    r = float(sensor_range)
    f = np.zeros(N_FEATURES, np.float32)
    f[0] = stay_cost / r
    at = np.asarray([pose], np.int64)
    f[5] = min(_nearest(at, teammates)[0] / r, FAR)
    f[6] = min(_nearest(at, claimed)[0] / r, FAR)
    return f


def observe(known: np.ndarray, pose: Cell, teammates: list[Cell], claimed: list[Cell], min_frontier: int = 5,
            k_max: int = K_MAX, sensor_range: int = DEFAULT_RANGE, stay_cost: float = 0.0) -> Candidates:
    """:func:`candidate_set` on a fresh search of ``known`` from ``pose``, with the path to every candidate
    (a descent of the same search each: no second search when the robot then drives to one)."""
    with Surveyor(known, pose, min_frontier) as sv:
        c = candidate_set(sv, teammates, claimed, k_max, sensor_range, stay_cost)
        return replace(c, paths=tuple(sv.path((int(r), int(col)))[0] for r, col in c.goals[: c.count]))


def _nearest(goals: np.ndarray, cells: list[Cell]) -> np.ndarray:
    """Euclidean distance from each goal (k, 2) to the nearest of ``cells`` (inf when there are none)."""
    if not cells:
        return np.full(len(goals), np.inf)
    d = goals[:, None, :].astype(float) - np.asarray(cells, float)[None, :, :]
    return np.sqrt((d * d).sum(axis=2)).min(axis=1)
