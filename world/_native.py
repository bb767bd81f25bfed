"""ctypes bindings of the world's C kernels (``world/_scanc.c``, built by ``pip install``).

Arguments are raw buffer addresses of C-contiguous numpy arrays; the wrappers below,
:mod:`world.sensor` and :mod:`world.sim` check and pass them. ``CDLL`` releases the GIL
during every call, so a learner thread runs while the world senses.
"""

from __future__ import annotations

import ctypes
import importlib.util

import numpy as np

_spec = importlib.util.find_spec("world._scanc")
if _spec is None or _spec.origin is None:
    raise ImportError("the world's C kernels (world._scanc) are not built: reinstall with `pip install -e .`")
lib = ctypes.CDLL(_spec.origin)
_P, _I, _U8 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_uint8
lib.sc_rays.argtypes = [_P, _I, _P, _P, _P, _I, _I, _U8, _P]
lib.sc_rays.restype = None
lib.sc_gather.argtypes = [_P, _I, _I, _P, _I, _P, _P, _U8, _P, _P]
lib.sc_gather.restype = _I
lib.sc_reveal.argtypes = [_P, _I, _P, _P, _U8, _P]
lib.sc_reveal.restype = _I
lib.sc_observe.argtypes = [_P, _I, _P, _P, _P]
lib.sc_observe.restype = None


class ScanArgs(ctypes.Structure):
    """A scanner's fixed kernel arguments, ``sc_scan_args`` in ``_scanc.c`` (built once, passed by reference)."""

    _fields_ = [("padded", _P), ("ray_off", _P), ("ids", _P), ("lengths", _P), ("n_rays", _I), ("stride", _I),
                ("hit", _P), ("n_cells", _I), ("cell_off_padded", _P), ("cell_off", _P),
                ("free_value", _U8), ("unknown_value", _U8), ("range", _I), ("row_stride", _I)]


lib.sc_sense.argtypes = [ctypes.POINTER(ScanArgs), _I, _I, _P, _P, _P, _P, _P]
lib.sc_sense.restype = _I
lib.sc_fuse.argtypes = [_P, _I, _P, _P, _P, _I, _I, _U8, _P]
lib.sc_fuse.restype = None
lib.sc_move_all.argtypes = [ctypes.POINTER(ScanArgs), _P, _I, _I, _I, _P, _P, _P, _P, _P, _P, _P, _P, _P]
lib.sc_move_all.restype = None
lib.sc_walk.argtypes = [ctypes.POINTER(ScanArgs), _P, _I, _I, _I, _P, _P, _P, _I, _I, ctypes.c_double, ctypes.c_double,
                        *[_P] * 20]
lib.sc_walk.restype = _I


def _check(dtype: type, *arrays: np.ndarray) -> None:
    if any(a.dtype != dtype or not a.flags.c_contiguous for a in arrays):
        raise TypeError(f"the C kernels need C-contiguous {np.dtype(dtype).name} arrays")


def reveal(flat: np.ndarray, truth: np.ndarray, local: np.ndarray, unknown: int) -> np.ndarray:
    """Cells of ``flat`` still ``unknown`` in the flat map ``local`` take their state from ``truth``; those cells."""
    _check(np.int64, flat)
    _check(np.uint8, truth, local)
    out = np.empty(flat.size, dtype=np.int64)
    n = lib.sc_reveal(flat.ctypes.data, flat.size, truth.ctypes.data, local.ctypes.data, unknown, out.ctypes.data)
    return out[:n]


def observe(flat: np.ndarray, mine: np.ndarray, anyone: np.ndarray) -> tuple[int, int]:
    """Flag the cells ``flat`` in the boolean masks ``mine`` and ``anyone``; how many were new to each."""
    _check(np.int64, flat)
    _check(np.bool_, mine, anyone)
    counts = np.zeros(2, dtype=np.int64)
    lib.sc_observe(flat.ctypes.data, flat.size, mine.ctypes.data, anyone.ctypes.data, counts.ctypes.data)
    return int(counts[0]), int(counts[1])


def address(dtype: type, a: np.ndarray) -> int:
    """The buffer address of ``a``, checked to be a C-contiguous ``dtype`` array (what a kernel may read flat)."""
    _check(dtype, a)
    return a.ctypes.data
