"""ctypes bindings of the C kernels in ``agents/_gridc.c`` (built by ``pip install``).

Compiled C rather than a JIT: a robot process then needs neither numba nor LLVM,
which keeps it small (a JIT runtime alone took about 150 MB resident per process)
and quick to start. Arguments are raw buffer addresses of C-contiguous numpy
arrays, checked by the Python wrappers in ``agents.gridsearch`` and friends.
"""

from __future__ import annotations

import ctypes
import importlib.util

import numpy as np

_spec = importlib.util.find_spec("agents._gridc")
if _spec is None or _spec.origin is None:
    raise ImportError("the C kernels (agents._gridc) are not built: reinstall with `pip install -e .`")
lib = ctypes.CDLL(_spec.origin)

_P, _I = ctypes.c_void_p, ctypes.c_int64
lib.fx_dijkstra.argtypes = [_P, _I, _I, _I, _I, _I, _P, _P, _P, _P, _P, _P, _P, _P, _P]
lib.fx_dijkstra.restype = _I
lib.fx_reset.argtypes = [_P, _P, _P, _P, _I, _P, _I]
lib.fx_reset.restype = None
lib.fx_descend.argtypes = [_P, _P, _I, _I, _I, _I, _P, _I]
lib.fx_descend.restype = _I
lib.fx_label.argtypes = [_P, _I, _I, _P, _P, _P, _P]
lib.fx_label.restype = _I
lib.fx_pool_counts.argtypes = [_P, _I, _I, _I, _I, _I, _P]
lib.fx_pool_counts.restype = None
lib.fx_potential_descent.argtypes = [_P, _P, _P, _I, _I, _I, _I, _I, _P]
lib.fx_potential_descent.restype = None


def ptr(a: np.ndarray) -> int:
    """The buffer address of a C-contiguous array (raises otherwise: C reads it flat)."""
    if not a.flags.c_contiguous:
        raise ValueError("the C kernels need C-contiguous arrays")
    return a.ctypes.data
