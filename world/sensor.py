"""A 360 degree, range-limited ray-casting sensor on the ground truth.

Rays leave the robot's cell centre towards every cell on the rim of the square of
half-width ``range``; each ray walks its cells in order and stops at, and reveals,
the first occupied cell. Cells farther than ``range`` (Euclidean, centre to centre)
are never seen; the outside of the building blocks rays and is never revealed.
The rays are precomputed once; a scan walks them and gathers the visible cells
in a small C kernel (``world/_scanc.c``, built by ``pip install``) that stops each
ray at its first occupied cell, where a vectorized numpy walk would pay for every
cell of every ray however early it is blocked.
"""

from __future__ import annotations

import ctypes
import functools
from collections.abc import Iterator

import numpy as np

from world._native import ScanArgs
from world._native import lib as _lib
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
        self._ids = np.ascontiguousarray(ids.reshape(valid.shape), dtype=np.int32)  # fewer than (2 * 500 + 1)^2
        self._lengths = valid.sum(axis=1).astype(np.int64)
        self._rays = offsets

    @staticmethod
    @functools.lru_cache(maxsize=8)
    def shared(range_cells: int = DEFAULT_RANGE) -> Sensor:
        """One sensor per range for the whole process (its rays never change, and building them is the costly part)."""
        return Sensor(range_cells)

    def bind(self, truth: np.ndarray) -> Scanner:
        """A scanner for one ground truth (padded once, so scans need no bounds checks)."""
        return Scanner(self, truth)


class Scanner:
    """A :class:`Sensor` bound to one ground-truth map."""

    def __init__(self, sensor: Sensor, truth: np.ndarray) -> None:
        r = sensor.range
        self.sensor = sensor
        self.shape = truth.shape
        padded = np.pad(np.asarray(truth, dtype=np.uint8), r, constant_values=UNKNOWN)
        wp = padded.shape[1]
        self._padded = padded.ravel()
        self._row_stride = wp
        ray_off = sensor._rays[..., 0] * wp + sensor._rays[..., 1]
        if np.abs(ray_off).max() >= 2**31:
            raise ValueError(f"a map {wp} cells wide (padded) is too wide for the sensor's kernels")
        self._ray_off = np.ascontiguousarray(ray_off, dtype=np.int32)
        self._cell_off_padded = np.ascontiguousarray(sensor.offsets[:, 0] * wp + sensor.offsets[:, 1], dtype=np.int64)
        self._cell_off = np.ascontiguousarray(sensor.offsets[:, 0] * truth.shape[1] + sensor.offsets[:, 1],
                                              dtype=np.int64)
        # The kernels' fixed arguments (the arrays above live as long as this scanner).
        self._rays_args = (self._padded.ctypes.data, self._ray_off.ctypes.data, sensor._ids.ctypes.data,
                           sensor._lengths.ctypes.data, len(sensor._lengths), self._ray_off.shape[1])
        self._gather_args = (len(self._cell_off), self._cell_off_padded.ctypes.data, self._cell_off.ctypes.data)
        # Scratch reused by every scan (the gather leaves `hit` zeroed); a scanner serves one thread.
        self._hit = np.zeros(len(self._cell_off), dtype=np.uint8)
        self._flat = np.empty(len(self._cell_off), dtype=np.int64)
        self._states = np.empty(len(self._cell_off), dtype=np.uint8)
        self._scratch = (self._hit.ctypes.data, self._flat.ctypes.data, self._states.ctypes.data)
        self._args = ctypes.pointer(ScanArgs(*self._rays_args, self._scratch[0], *self._gather_args, FREE, UNKNOWN,
                                             r, wp))
        self.n_cells = len(self._cell_off)  # the most cells one scan can see
        self._new = np.empty(self.n_cells, dtype=np.int64)  # what :meth:`sense` revealed
        self._counts = np.zeros(2, dtype=np.int64)
        self._sense_out = (self._new.ctypes.data, self._counts.ctypes.data)

    def __deepcopy__(self, memo: dict) -> Scanner:
        """A copied world shares its scanner: the kernels hold raw pointers to this one's arrays, so copies of
        them would be read while the originals are written; the scanner itself never changes."""
        return self

    def scan(self, pose: Cell) -> tuple[np.ndarray, np.ndarray]:
        """Visible cells from ``pose``: flat indices into the map and their true states."""
        r = self.sensor.range
        if not (0 <= pose[0] < self.shape[0] and 0 <= pose[1] < self.shape[1]):
            raise ValueError(f"pose {pose} is outside the map {self.shape}")
        base = (pose[0] + r) * self._row_stride + pose[1] + r
        n_cells, cell_off_padded, cell_off = self._gather_args
        padded, ray_off, ids, lengths, n_rays, stride = self._rays_args
        hit, flat, states = self._scratch
        # A ray sees its cells up to and including the first one that is not free.
        _lib.sc_rays(padded, base, ray_off, ids, lengths, n_rays, stride, FREE, hit)
        k = _lib.sc_gather(padded, base, pose[0] * self.shape[1] + pose[1], hit, n_cells,
                           cell_off_padded, cell_off, UNKNOWN, flat, states)
        return self._flat[:k].copy(), self._states[:k].copy()

    def sense(self, pose: Cell, local: int, mine: int, anyone: int) -> tuple[np.ndarray, int, int]:
        """Scan from ``pose`` straight into one robot's maps, given as raw addresses of flat arrays of this map's
        size (``local`` uint8, ``mine`` and ``anyone`` bool): one kernel call doing what :meth:`scan`, then
        revealing the cells in ``local`` and flagging them in ``mine`` and ``anyone``, would. Returns the cells
        ``local`` gained (in scan order) and how many cells were new to ``mine`` and to ``anyone``."""
        r = self.sensor.range
        if not (0 <= pose[0] < self.shape[0] and 0 <= pose[1] < self.shape[1]):
            raise ValueError(f"pose {pose} is outside the map {self.shape}")
        base = (pose[0] + r) * self._row_stride + pose[1] + r
        n = _lib.sc_sense(self._args, base, pose[0] * self.shape[1] + pose[1], local, mine, anyone, *self._sense_out)
        own, new_to_anyone = self._counts.tolist()
        return self._new[:n].copy(), own, new_to_anyone


def resense(truth: np.ndarray, trails: list[list[Cell]], range_cells: int = DEFAULT_RANGE,
            steps: int | None = None) -> Iterator[np.ndarray]:
    """The known map after each step 0, 1, ... of ``trails`` (every robot scans its k-th cell at step k), fused
    every step: a run's map rebuilt from its trajectories. One array, updated in place and yielded each step;
    ``steps`` defaults to the longest trail's length (a trail shorter than that stops scanning)."""
    scanner = Sensor(range_cells).bind(truth)
    known = np.full(truth.shape, UNKNOWN, dtype=np.uint8)
    flat = known.reshape(-1)
    for k in range(max(map(len, trails), default=0) if steps is None else steps):
        for t in trails:
            if k < len(t):
                cells, states = scanner.scan((int(t[k][0]), int(t[k][1])))
                flat[cells] = states
        yield known
