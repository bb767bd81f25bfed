"""A 360 degree, range-limited ray-casting sensor on the ground truth.

Rays leave the robot's cell centre towards every cell on the rim of the square of
half-width ``range``; each ray walks its cells in order and stops at, and reveals,
the first occupied cell. Cells farther than ``range`` (Euclidean, centre to centre)
are never seen; the outside of the building blocks rays and is never revealed.
The rays are precomputed once, so a scan is a few vectorized numpy operations on
the cells of the window around the robot only.
"""

from __future__ import annotations

import numpy as np

from world.grid import FREE, UNKNOWN, Cell

DEFAULT_RANGE = 35


def _ray_cells(r: int, target: tuple[int, int]) -> list[tuple[int, int]]:
    """Cells crossed by the segment from (0,0) to ``target``, in order, within radius ``r``."""
    ty, tx = target
    n = int(np.ceil(max(abs(ty), abs(tx)) * 2)) + 1
    t = np.linspace(0.0, 1.0, n + 1)[1:]
    ys = np.rint(t * ty).astype(int)
    xs = np.rint(t * tx).astype(int)
    out: list[tuple[int, int]] = [(0, 0)]
    for y, x in zip(ys.tolist(), xs.tolist(), strict=True):
        if y * y + x * x > r * r:
            break
        if not out or out[-1] != (y, x):
            out.append((y, x))
    return out


class Sensor:
    """Precomputed rays for one range; :meth:`bind` it to a map to scan."""

    def __init__(self, range_cells: int = DEFAULT_RANGE) -> None:
        if not 1 <= int(range_cells) <= 500:
            raise ValueError(f"sensor range must be 1..500 cells, got {range_cells}")
        self.range = r = int(range_cells)
        rim = [(y, x) for y in range(-r, r + 1) for x in range(-r, r + 1) if max(abs(y), abs(x)) == r]
        rays = [_ray_cells(r, t) for t in rim]
        length = max(len(ray) for ray in rays)
        offsets = np.zeros((len(rays), length, 2), dtype=np.int64)
        valid = np.zeros((len(rays), length), dtype=bool)
        for i, ray in enumerate(rays):
            offsets[i, : len(ray)] = ray
            offsets[i, len(ray):] = ray[-1]
            valid[i, : len(ray)] = True
        # Every distinct offset gets an id so a scan can report each visible cell once.
        uniq, ids = np.unique(offsets.reshape(-1, 2), axis=0, return_inverse=True)
        self.offsets = uniq
        self._ids = ids.reshape(valid.shape)
        self._valid = valid
        self._rays = offsets

    def bind(self, truth: np.ndarray) -> Scanner:
        """A scanner for one ground truth (padded once, so scans need no bounds checks)."""
        return Scanner(self, truth)


class Scanner:
    """A :class:`Sensor` bound to one ground-truth map."""

    def __init__(self, sensor: Sensor, truth: np.ndarray) -> None:
        r = sensor.range
        self.sensor = sensor
        self.shape = truth.shape
        padded = np.pad(truth, r, constant_values=UNKNOWN)
        wp = padded.shape[1]
        self._padded = padded.ravel()
        self._row_stride = wp
        self._ray_off = sensor._rays[..., 0] * wp + sensor._rays[..., 1]
        self._cell_off_padded = sensor.offsets[:, 0] * wp + sensor.offsets[:, 1]
        self._cell_off = sensor.offsets[:, 0] * truth.shape[1] + sensor.offsets[:, 1]
        self._steps = np.arange(sensor._rays.shape[1])[None, :]

    def scan(self, pose: Cell) -> tuple[np.ndarray, np.ndarray]:
        """Visible cells from ``pose``: flat indices into the map and their true states."""
        r = self.sensor.range
        base = (pose[0] + r) * self._row_stride + pose[1] + r
        # A ray sees its cells up to and including the first one that is not free.
        blocked = self._padded.take(base + self._ray_off) != FREE
        first = blocked.argmax(axis=1)
        first[~blocked.any(axis=1)] = blocked.shape[1]
        seen = (self._steps <= first[:, None]) & self.sensor._valid
        hit = np.zeros(len(self._cell_off), dtype=bool)
        hit[self.sensor._ids[seen]] = True
        states = self._padded.take(base + self._cell_off_padded[hit])
        keep = states != UNKNOWN
        flat = pose[0] * self.shape[1] + pose[1] + self._cell_off[hit][keep]
        return flat, states[keep]
