"""What a learned actor sees and how its direction picks a frontier (shared by training and robots).

Only numpy and the navigation survey: a robot process running a learned actor
imports this, not the training environment.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agents._native import lib, ptr
from agents.frontiers import disk_cells, unknown_within
from agents.navigation import Survey, Surveyor, cell_of
from world.grid import Cell
from world.sensor import DEFAULT_RANGE


def block_counts(known: np.ndarray, size: int) -> tuple[np.ndarray, int, int]:
    """Cells of each state (free, occupied, unknown) per block of ``known`` cut into ``size`` x ``size``
    blocks of bh = ceil(h / size) x bw = ceil(w / size) cells: (3, size, size) int32, bh, bw.

    Blocks that stick out past the map count the missing cells as none of the three.
    """
    known = np.ascontiguousarray(known, dtype=np.uint8)
    h, w = known.shape
    bh, bw = math.ceil(h / size), math.ceil(w / size)
    counts = np.zeros((3, size, size), dtype=np.int32)
    lib.fx_pool_counts(ptr(known), h, w, size, bh, bw, ptr(counts))
    return counts, bh, bw


def encode_map(known: np.ndarray, positions: list[Cell], size: int) -> np.ndarray:
    """(4, size, size) float32: the fraction of each block that is free, occupied, unknown; 1 where a robot is."""
    return encode_counts(block_counts(known, size), positions, size)


def encode_counts(pooled: tuple[np.ndarray, int, int], positions: list[Cell], size: int) -> np.ndarray:
    """:func:`encode_map` from the map's :func:`block_counts` (one count serves every robot whose map it is)."""
    counts, bh, bw = pooled
    block = bh * bw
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
    return pooled_vector(block_counts(known, obs_size), known.shape, pose, obs_size)


def pooled_vector(pooled: tuple[np.ndarray, int, int], shape: tuple[int, int], pose: Cell, obs_size: int) -> np.ndarray:
    """:func:`observation_vector` from the :func:`block_counts` of a map of ``shape``."""
    h, w = shape
    loc = np.array([pose[0] / max(h - 1, 1), pose[1] / max(w - 1, 1)], dtype=np.float32)
    return np.concatenate([encode_counts(pooled, [pose], obs_size).ravel(), loc])


OBS_KINDS = ("pooled", "egocentric")
EGO_SCALES = (1, 4, 16)  # map cells per observation cell at each scale of an egocentric observation


def egocentric_counts(known: np.ndarray, pose: Cell, size: int, scale: int) -> np.ndarray:
    """Cells of each state per ``scale`` x ``scale`` block of the ``size * scale`` square around ``pose``:
    (3, size, size) int32, with ``pose`` in block (size // 2, size // 2); cells outside the map count as none.

    The window is copied into a buffer padded with 3 (a state the C kernel skips), then block-counted.
    """
    side = size * scale
    r0, c0 = pose[0] - side // 2, pose[1] - side // 2
    h, w = known.shape
    window = np.full((side, side), 3, dtype=np.uint8)
    rs, re, cs, ce = max(r0, 0), min(r0 + side, h), max(c0, 0), min(c0 + side, w)
    if rs < re and cs < ce:
        window[rs - r0:re - r0, cs - c0:ce - c0] = known[rs:re, cs:ce]
    counts = np.zeros((3, size, size), dtype=np.int32)
    lib.fx_pool_counts(ptr(window), side, side, size, scale, scale, ptr(counts))
    return counts


def egocentric_vector(known: np.ndarray, pose: Cell, size: int, scales: tuple[int, ...] = EGO_SCALES) -> np.ndarray:
    """A robot-centred observation: per scale, the free, occupied, unknown fraction of each block, flattened.

    No absolute location: the same surroundings give the same vector anywhere on any map.
    The fraction of a block outside the map is 1 minus its three values.
    """
    out = np.empty((len(scales), 3, size, size), dtype=np.float32)
    for i, s in enumerate(scales):
        np.divide(egocentric_counts(known, pose, size, s), np.float32(s * s), out=out[i], dtype=np.float32)
    return out.ravel()


@dataclass(frozen=True)
class ObsSpec:
    """What an actor's input is: the kind (``pooled`` or ``egocentric``), cells a side, and the egocentric scales.

    One value shared by the environment, exported actors' metadata, :class:`~agents.policies.learned.Learned`
    and the distributed robots, so every one of them encodes exactly as training did.
    """

    kind: str = "pooled"
    size: int = 24
    scales: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in OBS_KINDS:
            raise ValueError(f"observation kind {self.kind!r} is not one of {OBS_KINDS}")
        if not 1 <= self.size <= 1024:
            raise ValueError(f"observation size {self.size} is not in 1..1024")
        if self.kind == "pooled" and self.scales:
            raise ValueError("a pooled observation has no scales")
        if self.kind == "egocentric" and not (1 <= len(self.scales) <= 8 and all(1 <= s <= 256 for s in self.scales)):
            raise ValueError(f"egocentric scales must be 1 to 8 integers in 1..256, got {list(self.scales)}")

    @classmethod
    def of(cls, kind: str, size: int, scales: tuple[int, ...] | list[int] = EGO_SCALES) -> ObsSpec:
        """The spec for ``kind`` (``scales`` are dropped for pooled)."""
        return cls(kind, int(size), tuple(int(s) for s in scales) if kind == "egocentric" else ())

    @classmethod
    def from_meta(cls, meta: dict) -> ObsSpec:
        """The spec an actor file records; a file without ``obs`` is pooled (every actor before egocentric)."""
        return cls(str(meta.get("obs", "pooled")), int(meta.get("obs_size", 24)),
                   tuple(int(s) for s in meta.get("obs_scales", ())))

    def meta(self) -> dict:
        """The actor-metadata fields that :meth:`from_meta` reads back."""
        return {"obs": self.kind, "obs_size": self.size, **({"obs_scales": list(self.scales)} if self.scales else {})}

    @property
    def dim(self) -> int:
        """Length of the observation vector."""
        return 4 * self.size**2 + 2 if self.kind == "pooled" else 3 * len(self.scales) * self.size**2

    def encode(self, known: np.ndarray, pose: Cell) -> np.ndarray:
        """Robot ``pose``'s observation of its local map ``known``."""
        if self.kind == "pooled":
            return observation_vector(known, pose, self.size)
        return egocentric_vector(known, pose, self.size, self.scales)

    def check(self, obs_dim: int, what: str) -> None:
        """Raise a clear ValueError if an actor taking ``obs_dim`` inputs does not fit this observation."""
        if obs_dim != self.dim:
            raise ValueError(f"{what}: actor takes {obs_dim} inputs, the {self} observation gives {self.dim}")

    def __str__(self) -> str:
        return f"{self.kind} {self.size}x{self.size}" + (f" at scales {list(self.scales)}" if self.scales else "")


def bearing(frm: Cell, to: np.ndarray) -> np.ndarray:
    """Direction angle(s) from ``frm`` to cells ``to`` (k, 2): 0 east, pi/2 north."""
    return np.arctan2(frm[0] - to[:, 0], to[:, 1] - frm[1])


def angle_gap(a: np.ndarray, b: float) -> np.ndarray:
    """Absolute difference of angles, wrapped to [0, pi]."""
    return np.abs((a - b + np.pi) % (2 * np.pi) - np.pi)


DIRECTION_WEIGHT = 10.0  # cells of path cost per radian of bearing gap


def rule_scores(s: Survey, pose: Cell, action: float, direction_weight: float = DIRECTION_WEIGHT,
                info_weight: float = 0.0) -> np.ndarray:
    """Every cluster's ``path cost + direction_weight * bearing gap - info_weight * unknown cells within 35``
    (see :func:`select_frontier`)."""
    w = s.known.shape[1]
    goals = np.stack([s.cluster_goal // w, s.cluster_goal % w], axis=1)
    cost = s.cluster_cost + direction_weight * angle_gap(bearing(pose, goals), float(action))
    if info_weight:
        cost = cost - info_weight * unknown_within(s.known, goals, DEFAULT_RANGE)
    return cost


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
    return int(np.argmin(rule_scores(s, pose, action, direction_weight, info_weight)))


def rule_slack(direction_weight: float, info_weight: float) -> float:
    """How much farther than the nearest cluster the rule can reach: its bearing term lies in
    [0, pi] and its information term in [0, cells of the sensor disk]."""
    return abs(direction_weight) * 4.0 + abs(info_weight) * disk_cells(DEFAULT_RANGE)


def rule_floor(direction_weight: float, info_weight: float) -> float:
    """The least the rule's bearing and information terms can add to a cluster's path cost (at most 0)."""
    return min(direction_weight * np.pi, 0.0) + min(-info_weight * disk_cells(DEFAULT_RANGE), 0.0)


def frontier_for(sv: Surveyor, pose: Cell, action: float, direction_weight: float = DIRECTION_WEIGHT,
                 info_weight: float = 0.0) -> Cell | None:
    """The goal :func:`select_frontier` picks, searching only as far as a cluster could still win.

    A cluster beyond path cost R scores more than R + :func:`rule_floor`, so once the search has
    settled every cell within the best score among the nearest clusters minus that floor, no cluster
    it has not reached can win (nor tie: the bound is strict).
    """
    s = sv.nearest()
    if len(s) == 0:
        return None
    if not sv.complete:
        best = float(rule_scores(s, pose, action, direction_weight, info_weight).min())
        radius = min(float(s.cluster_cost.min()) + rule_slack(direction_weight, info_weight),
                     best - rule_floor(direction_weight, info_weight))
        s = sv.within(radius + 1e-6)
    k = select_frontier(s, pose, action, direction_weight, info_weight)
    return None if k is None else cell_of(int(s.cluster_goal[k]), s.known.shape)
