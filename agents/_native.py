"""ctypes bindings of the C kernels in ``agents/_gridc.c`` (built by ``pip install``).

Compiled C rather than a JIT: a robot process then needs neither numba nor LLVM,
which keeps it small (no JIT runtime resident in every process) and quick to
start. Arguments are raw buffer addresses of C-contiguous numpy arrays, checked
by the Python wrappers in ``agents.gridsearch`` and friends.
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


class SearchState(ctypes.Structure):
    """The C ``Search`` of ``agents/_gridc.c``: buffers and queue positions of one resumable Dijkstra."""

    _fields_ = [("known", _P), ("h", _I), ("w", _I), ("start", _I), ("flood", _I), ("exclude_start", _I),
                ("min_size", _I), ("dist", _P), ("done", _P), ("touched", _P), ("sq", _P), ("gq", _P),
                ("label", _P), ("fcells", _P), ("c_first", _P), ("c_size", _P), ("c_rep", _P), ("c_goal", _P),
                ("c_cy", _P), ("c_cx", _P), ("c_cost", _P), ("s_head", _I), ("s_tail", _I), ("g_head", _I),
                ("g_tail", _I), ("n_touched", _I), ("n_fcells", _I), ("n_clusters", _I), ("n_reached", _I),
                ("n_big", _I)]


_S = ctypes.POINTER(SearchState)
lib.fx_search_begin.argtypes = [_S]
lib.fx_search_begin.restype = None
lib.fx_search_run.argtypes = [_S, ctypes.c_double, _I, _I]
lib.fx_search_run.restype = _I
lib.fx_search_reset.argtypes = [_S]
lib.fx_search_reset.restype = None
lib.fx_search_export.argtypes = [_S, _P]
lib.fx_search_export.restype = None
lib.fx_mmpf_descent.argtypes = [_P, _I, _I, _P, _P, _I, _P, _I, ctypes.c_double, ctypes.c_double, _I, _P, _P, _P,
                                _I, _I, _I, _P]
lib.fx_mmpf_descent.restype = None
lib.fx_unknown_within.argtypes = [_P, _I, _I, _P, _I, _I, _P]
lib.fx_unknown_within.restype = None
lib.fx_survey_kept.argtypes = [_S, _P, _P, _P, _P]
lib.fx_survey_kept.restype = _I
lib.fx_count_big_clusters.argtypes = [_P, _I, _I, _I, _P, _P, _P]
lib.fx_count_big_clusters.restype = _I
lib.fx_new_free.argtypes = [_P, _P, _I, _P]
lib.fx_new_free.restype = _I
lib.fx_search_extend.argtypes = [_S, _P, _I]
lib.fx_search_extend.restype = _I


def ptr(a: np.ndarray) -> int:
    """The buffer address of a C-contiguous array (raises otherwise: C reads it flat)."""
    if not a.flags.c_contiguous:
        raise ValueError("the C kernels need C-contiguous arrays")
    return a.ctypes.data
