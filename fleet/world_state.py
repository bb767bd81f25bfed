"""A world's saved state: plain arrays and a JSON header in one ``.npz`` file, never pickled.

The world process saves its state as it runs so that a world that died can be restarted from
it (``fleet up`` does, ``--resume``). This module only writes and reads the file, and decides
when a save is due; what the arrays and the header hold is the world's business.
"""

from __future__ import annotations

import json
import threading
import time
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from world.maps import MapError

FORMAT = "fleet-world-state-v1"


class StateSaver:
    """Saves a world's state to ``path`` on a background thread, no more often than the run can afford.

    A save is due every ``every`` steps (0: never), at least ``interval_s`` apart, and never more
    often than 20 times what the last save held the run up: the arrays are copied while robots
    wait, and a fast lock-step run would otherwise spend much of its time saving.
    """

    def __init__(self, path: Path, every: int, interval_s: float) -> None:
        self.path = path
        self.every = every
        self.interval_s = interval_s
        self.saved_step = 0  # the step of the last save (or of the state the run resumed from)
        self.saved_at = -float("inf")  # monotonic time of the last save
        self.cost_s = 0.0  # how long the last save held up the run (copying its arrays)
        self._thread: threading.Thread | None = None

    def due(self, step: int) -> bool:
        """Whether the state at ``step`` should be saved now."""
        gap = max(self.interval_s, 20 * self.cost_s)
        return bool(self.every and step - self.saved_step >= self.every and time.monotonic() - self.saved_at >= gap)

    def save(self, step: int, snapshot: Callable[[], tuple[dict, dict[str, np.ndarray]]]) -> None:
        """Save the state at ``step`` that ``snapshot`` gives (a JSON-able header, arrays), atomically.

        ``snapshot`` is called here, and its arrays copied, so that taking them counts in what the
        save held the run up; a background thread writes the file, and a save still being written
        is waited for first.
        """
        t0 = time.monotonic()
        meta, arrays = snapshot()
        copies = {k: np.array(v, copy=True) for k, v in arrays.items()}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.wait()
        header = {"format": FORMAT, **meta}
        self._thread = threading.Thread(target=self._write, args=(header, copies), name="state-saver", daemon=True)
        self._thread.start()
        self.saved_step = step
        self.saved_at = time.monotonic()
        self.cost_s = self.saved_at - t0

    def _write(self, meta: dict, arrays: dict[str, np.ndarray]) -> None:
        """Write to a temporary file, then move it into place: a crash never leaves half a state."""
        tmp = self.path.with_name(self.path.stem + ".tmp.npz")
        with tmp.open("wb") as f:
            np.savez(f, meta=np.array(json.dumps(meta)), **arrays)
        tmp.replace(self.path)

    def wait(self) -> None:
        """Until the last save is on disk."""
        if self._thread is not None:
            self._thread.join()
            self._thread = None


def read_state(path: Path, shape: tuple[int, int]) -> tuple[dict, dict[str, np.ndarray]]:
    """The header and arrays of a state saved by :class:`StateSaver` for a map of ``shape``.

    A file that is not such a state raises :class:`~world.maps.MapError` saying why.
    """
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(str(arrays.pop("meta")))
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
        raise MapError(f"{path}: not a readable world state ({type(exc).__name__}: {exc})") from None
    if meta.get("format") != FORMAT or tuple(meta["map_shape"]) != shape:
        raise MapError(f"{path}: not a world state for this map {shape}")
    return meta, arrays
