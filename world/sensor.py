"""A 360 degree, range-limited ray-casting sensor on the ground truth.

Rays leave the robot's cell centre towards every cell on the rim of the square of
half-width ``range``; each ray walks its cells in order and stops at, and reveals,
the first occupied cell. Cells farther than ``range`` (Euclidean, centre to centre)
are never seen; the outside of the building blocks rays and is never revealed.
The rays are precomputed once; a scan walks them and gathers the visible cells
in a small C kernel (``world/_scanc.c``, built by ``pip install``): 18 us per
scan at range 35, against 80 us for a vectorized numpy walk, which pays for
every cell of every ray however early it is blocked.
"""

from __future__ import annotations

import ctypes
import importlib.util

import numpy as np

from world.grid import FREE, UNKNOWN, Cell

_spec = importlib.util.find_spec("world._scanc")
if _spec is None or _spec.origin is None:
    raise ImportError("the sensor's C kernel (world._scanc) is not built: reinstall with `pip install -e .`")
_lib = ctypes.CDLL(_spec.origin)
_lib.sc_rays.argtypes = [ctypes.c_void_p, ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                         ctypes.c_int64, ctypes.c_int64, ctypes.c_uint8, ctypes.c_void_p]
_lib.sc_rays.restype = None
_lib.sc_gather.argtypes = [ctypes.c_void_p, ctypes.c_int64, ctypes.c_int64, ctypes.c_void_p, ctypes.c_int64,
                           ctypes.c_void_p, ctypes.c_void_p, ctypes.c_uint8, ctypes.c_void_p, ctypes.c_void_p]
_lib.sc_gather.restype = ctypes.c_int64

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
        self._ids = np.ascontiguousarray(ids.reshape(valid.shape), dtype=np.int64)
        self._lengths = valid.sum(axis=1).astype(np.int64)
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
        padded = np.pad(np.asarray(truth, dtype=np.uint8), r, constant_values=UNKNOWN)
        wp = padded.shape[1]
        self._padded = padded.ravel()
        self._row_stride = wp
        self._ray_off = np.ascontiguousarray(sensor._rays[..., 0] * wp + sensor._rays[..., 1], dtype=np.int64)
        self._cell_off_padded = np.ascontiguousarray(sensor.offsets[:, 0] * wp + sensor.offsets[:, 1], dtype=np.int64)
        self._cell_off = np.ascontiguousarray(sensor.offsets[:, 0] * truth.shape[1] + sensor.offsets[:, 1],
                                              dtype=np.int64)
        # The kernels' fixed arguments (the arrays above live as long as this scanner).
        self._rays_args = (self._padded.ctypes.data, self._ray_off.ctypes.data, sensor._ids.ctypes.data,
                           sensor._lengths.ctypes.data, len(sensor._lengths), self._ray_off.shape[1])
        self._gather_args = (len(self._cell_off), self._cell_off_padded.ctypes.data, self._cell_off.ctypes.data)

    def scan(self, pose: Cell) -> tuple[np.ndarray, np.ndarray]:
        """Visible cells from ``pose``: flat indices into the map and their true states."""
        r = self.sensor.range
        if not (0 <= pose[0] < self.shape[0] and 0 <= pose[1] < self.shape[1]):
            raise ValueError(f"pose {pose} is outside the map {self.shape}")
        base = (pose[0] + r) * self._row_stride + pose[1] + r
        n_cells, cell_off_padded, cell_off = self._gather_args
        hit = np.zeros(n_cells, dtype=np.uint8)
        padded, ray_off, ids, lengths, n_rays, stride = self._rays_args
        # A ray sees its cells up to and including the first one that is not free.
        _lib.sc_rays(padded, base, ray_off, ids, lengths, n_rays, stride, FREE, hit.ctypes.data)
        flat = np.empty(n_cells, dtype=np.int64)
        states = np.empty(n_cells, dtype=np.uint8)
        k = _lib.sc_gather(padded, base, pose[0] * self.shape[1] + pose[1], hit.ctypes.data, n_cells,
                           cell_off_padded, cell_off, UNKNOWN, flat.ctypes.data, states.ctypes.data)
        return flat[:k].copy(), states[:k].copy()
