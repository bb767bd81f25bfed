"""Cell states and small grid helpers shared by every part of the project.

Maps are ``uint8`` arrays indexed ``[row, col]`` with the paper's cell states:
free 0, occupied 1, unknown 2. In a *ground-truth* map the unknown state marks the
outside of the building (Explore-Bench's PGM value 205): never traversable, never
seen by a sensor, never counted as explorable.
"""

from __future__ import annotations

import math

import numpy as np

FREE = 0
OCCUPIED = 1
UNKNOWN = 2

SQRT2 = math.sqrt(2.0)

Cell = tuple[int, int]

#: The eight moves of a robot, (d_row, d_col), and their lengths in cells.
MOVES = np.array([(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)])
MOVE_LENGTHS = np.where(np.abs(MOVES).sum(axis=1) == 2, SQRT2, 1.0)


def explorable_mask(truth: np.ndarray) -> np.ndarray:
    """Cells that count for coverage: ground-truth free or occupied."""
    return truth != UNKNOWN


def in_bounds(shape: tuple[int, int], cell: Cell) -> bool:
    """Whether ``cell`` lies inside a map of ``shape``."""
    return 0 <= cell[0] < shape[0] and 0 <= cell[1] < shape[1]


def step_length(a: Cell, b: Cell) -> float:
    """Length of one 8-connected move from ``a`` to ``b`` (1 or sqrt 2)."""
    return SQRT2 if (a[0] != b[0] and a[1] != b[1]) else 1.0


def is_valid_move(free: np.ndarray, a: Cell, b: Cell) -> bool:
    """One 8-connected move between free cells; a diagonal may not cut a corner.

    A diagonal move needs both orthogonal neighbours free, so a robot never slips
    between two diagonally touching wall cells.
    """
    dr, dc = b[0] - a[0], b[1] - a[1]
    if max(abs(dr), abs(dc)) != 1 or not in_bounds(free.shape, b) or not in_bounds(free.shape, a):
        return False
    if not (free[a] and free[b]):
        return False
    if dr and dc:
        return bool(free[a[0] + dr, a[1]] and free[a[0], a[1] + dc])
    return True


def path_length(path: np.ndarray | list[Cell]) -> float:
    """Summed length of an 8-connected path given as a sequence of cells."""
    p = np.asarray(path, dtype=np.int64).reshape(-1, 2)
    if len(p) < 2:
        return 0.0
    diag = np.all(np.diff(p, axis=0) != 0, axis=1)
    return float(np.count_nonzero(~diag) + SQRT2 * np.count_nonzero(diag))
