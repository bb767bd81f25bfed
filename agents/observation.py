"""What a learned actor sees and how its direction picks a frontier (shared by training and robots).

Only numpy and the navigation survey: a robot process running a learned actor
imports this, not the training environment.
"""

from __future__ import annotations

import math

import numpy as np

from agents.frontiers import unknown_within
from agents.navigation import Survey, cell_of
from world.grid import FREE, OCCUPIED, UNKNOWN, Cell
from world.sensor import DEFAULT_RANGE


def pool(mask: np.ndarray, size: int) -> np.ndarray:
    """Fraction of each of ``size`` x ``size`` blocks that is set (the map is padded to fit)."""
    h, w = mask.shape
    bh, bw = math.ceil(h / size), math.ceil(w / size)
    padded = np.zeros((bh * size, bw * size), dtype=np.float32)
    padded[:h, :w] = mask
    return padded.reshape(size, bh, size, bw).mean(axis=(1, 3))


def encode_map(known: np.ndarray, positions: list[Cell], size: int) -> np.ndarray:
    """(4, size, size): free, occupied, unknown, robot positions."""
    pos = np.zeros(known.shape, dtype=bool)
    for r, c in positions:
        pos[r, c] = True
    h, w = known.shape
    block = math.ceil(h / size) * math.ceil(w / size)
    chans = [pool(known == FREE, size), pool(known == OCCUPIED, size), pool(known == UNKNOWN, size),
             np.minimum(pool(pos, size) * block, 1.0)]
    return np.stack(chans).astype(np.float32)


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
