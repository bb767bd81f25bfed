"""What a learned actor sees and how its direction picks a frontier (shared by training and robots).

Only numpy and the navigation survey: a robot process running a learned actor
imports this, not the training environment.
"""

from __future__ import annotations

import math

import numpy as np

from agents._native import lib, ptr
from agents.frontiers import disk_cells, unknown_within
from agents.navigation import Survey, Surveyor, cell_of
from world.grid import Cell
from world.sensor import DEFAULT_RANGE


def block_counts(known: np.ndarray, size: int) -> tuple[np.ndarray, int]:
    """Cells of each state (free, occupied, unknown) per block of ``known`` cut into ``size`` x ``size``
    blocks of ceil(h / size) x ceil(w / size) cells, and the cells per block: (3, size, size) int32, int.

    Blocks that stick out past the map count the missing cells as none of the three.
    """
    known = np.ascontiguousarray(known, dtype=np.uint8)
    h, w = known.shape
    bh, bw = math.ceil(h / size), math.ceil(w / size)
    counts = np.zeros((3, size, size), dtype=np.int32)
    lib.fx_pool_counts(ptr(known), h, w, size, bh, bw, ptr(counts))
    return counts, bh * bw


def encode_map(known: np.ndarray, positions: list[Cell], size: int) -> np.ndarray:
    """(4, size, size) float32: the fraction of each block that is free, occupied, unknown; 1 where a robot is."""
    counts, block = block_counts(known, size)
    h, w = known.shape
    bh, bw = math.ceil(h / size), math.ceil(w / size)
    out = np.zeros((4, size, size), dtype=np.float32)
    np.divide(counts, np.float32(block), out=out[:3], dtype=np.float32)
    robots = np.zeros((size, size), dtype=np.float32)
    for r, c in positions:
        robots[r // bh, c // bw] += 1
    # Written as the fraction of the block times its size, clipped to 1: the float32 rounding of that
    # product is part of what the shipped actors were trained on (1 - 6e-8 for some block sizes).
    np.minimum(robots / np.float32(block) * np.float32(block), np.float32(1.0), out=out[3])
    return out


def observation_vector(known: np.ndarray, pose: Cell, obs_size: int) -> np.ndarray:
    """A robot's observation: pooled map channels with its own position, then its location in [0, 1]."""
    h, w = known.shape
    loc = np.array([pose[0] / max(h - 1, 1), pose[1] / max(w - 1, 1)], dtype=np.float32)
    return np.concatenate([encode_map(known, [pose], obs_size).ravel(), loc])


def bearing(frm: Cell, to: np.ndarray) -> np.ndarray:
    """Direction angle(s) from ``frm`` to cells ``to`` (k, 2): 0 east, pi/2 north."""
    return np.arctan2(frm[0] - to[:, 0], to[:, 1] - frm[1])


def angle_gap(a: np.ndarray, b: float) -> np.ndarray:
    """Absolute difference of angles, wrapped to [0, pi]."""
    return np.abs((a - b + np.pi) % (2 * np.pi) - np.pi)


DIRECTION_WEIGHT = 10.0  # cells of path cost per radian of bearing gap


def select_frontier(s: Survey, pose: Cell, action: float, direction_weight: float = DIRECTION_WEIGHT,
                    info_weight: float = 0.0) -> int | None:
    """The cluster index an action's direction selects: the least
    ``path cost + direction_weight * bearing gap - info_weight * unknown cells within 35``.

    The gap (radians, 0..pi) is between the action and the bearing from the robot to the
    cluster's nearest cell. With weight 0 every action picks the nearest frontier; as
    the weight grows the rule tends to "closest bearing". The default, 10 cells per
    radian, lets a direction win over a frontier up to 31 cells nearer that lies the
    other way: a pure bearing rule sends robots on long detours to the last small
    frontiers. ``info_weight`` (cells of path per unknown cell within the sensor range,
    35 cells, of that nearest cell; 0 by default) adds the cost-function baseline's
    information term, so a direction steers among frontiers already weighed by what
    they would reveal. Ties go to the lowest cluster id.
    """
    if len(s) == 0:
        return None
    goals = np.stack([np.asarray(cell_of(int(g), s.known.shape)) for g in s.cluster_goal])
    cost = s.cluster_cost + direction_weight * angle_gap(bearing(pose, goals), float(action))
    if info_weight:
        cost = cost - info_weight * unknown_within(s.known, goals, DEFAULT_RANGE)
    return int(np.argmin(cost))


def rule_slack(direction_weight: float, info_weight: float) -> float:
    """How much farther than the nearest cluster the rule can reach: its bearing term lies in
    [0, pi] and its information term in [0, cells of the sensor disk]."""
    return abs(direction_weight) * 4.0 + abs(info_weight) * disk_cells(DEFAULT_RANGE)


def frontier_for(sv: Surveyor, pose: Cell, action: float, direction_weight: float = DIRECTION_WEIGHT,
                 info_weight: float = 0.0) -> Cell | None:
    """The goal :func:`select_frontier` picks, searching only as far as a cluster could still win."""
    s = sv.nearest()
    if len(s) == 0:
        return None
    if not sv.complete:
        s = sv.within(float(s.cluster_cost.min()) + rule_slack(direction_weight, info_weight) + 1e-6)
    k = select_frontier(s, pose, action, direction_weight, info_weight)
    return None if k is None else cell_of(int(s.cluster_goal[k]), s.known.shape)
