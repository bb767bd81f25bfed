"""A trained actor as plain arrays, run with numpy alone (robot processes import no torch).

The file is an ``.npz`` holding the layer weights ``w0, b0, w1, b1, ...`` and a
``meta`` JSON string (architecture, observation layout, SHA-256 of the weights). It
is loaded with ``allow_pickle=False``, so a tampered file can never run code; a
truncated or inconsistent one gives :class:`ActorFileError`.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

FORMAT = "fleet-actor-v1"


class ActorFileError(ValueError):
    """An actor weight file that cannot be used; the message says why."""


def weights_digest(arrays: list[np.ndarray]) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a, dtype=np.float32).tobytes())
    return h.hexdigest()


def save_arrays(path: str | Path, arrays: dict[str, np.ndarray], meta: dict, order: list[str]) -> Path:
    """Write float32 ``arrays`` and ``meta`` (with the SHA-256 of the arrays in ``order``) as an ``.npz``,
    atomically (a reader never sees half a file)."""
    path = Path(path)
    arrays = {k: np.asarray(v, dtype=np.float32) for k, v in arrays.items()}
    meta = dict(meta, sha256=weights_digest([arrays[k] for k in order]))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as f:
        np.savez(f, meta=np.array(json.dumps(meta)), **arrays)
    tmp.replace(path)
    return path


def load_arrays(path: str | Path, fmt: str, keys: Callable[[dict], list[str]], what: str) -> tuple[dict, dict]:
    """Read what :func:`save_arrays` wrote: the arrays named by ``keys(meta)`` (in digest order) and the meta,
    never unpickling; a missing, foreign, truncated or tampered file raises :class:`ActorFileError`."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            if meta.get("format") != fmt:
                raise ActorFileError(f"{path}: not a {fmt} file (format {meta.get('format')!r})")
            names = keys(meta)
            arrays = {k: z[k] for k in names}
    except FileNotFoundError:
        raise ActorFileError(f"{path}: file not found") from None
    except ActorFileError:
        raise
    except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
        raise ActorFileError(f"{path}: not a readable {what} file ({type(exc).__name__}: {exc})") from None
    if weights_digest([arrays[k] for k in names]) != meta.get("sha256"):
        raise ActorFileError(f"{path}: weights do not match their checksum (corrupt or tampered)")
    return arrays, meta


class NumpyActor:
    """An MLP actor: ReLU hidden layers, ``pi * tanh`` output (a direction in [-pi, pi])."""

    def __init__(self, weights: list[np.ndarray], biases: list[np.ndarray], meta: dict | None = None) -> None:
        if len(weights) != len(biases) or not weights:
            raise ActorFileError("an actor needs matching, non-empty weight and bias lists")
        for i, (w, b) in enumerate(zip(weights, biases, strict=True)):
            if w.ndim != 2 or b.shape != (w.shape[0],):
                raise ActorFileError(f"layer {i}: weight {w.shape} and bias {b.shape} do not fit")
            if i and w.shape[1] != weights[i - 1].shape[0]:
                raise ActorFileError(f"layer {i} takes {w.shape[1]} inputs, "
                                     f"layer {i - 1} gives {weights[i - 1].shape[0]}")
        self.weights = [np.asarray(w, dtype=np.float64) for w in weights]
        self.biases = [np.asarray(b, dtype=np.float64) for b in biases]
        self.meta = meta or {}

    @property
    def obs_dim(self) -> int:
        return self.weights[0].shape[1]

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Actions for one observation (obs_dim,) or a batch (n, obs_dim)."""
        x = np.asarray(obs, dtype=np.float64)
        if x.shape[-1] != self.obs_dim:
            raise ValueError(f"observation has {x.shape[-1]} values, the actor expects {self.obs_dim}")
        for w, b in zip(self.weights[:-1], self.biases[:-1], strict=True):
            x = np.maximum(x @ w.T + b, 0.0)
        return np.pi * np.tanh(x @ self.weights[-1].T + self.biases[-1])

    def save(self, path: str | Path) -> Path:
        arrays = {}
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            arrays[f"w{i}"], arrays[f"b{i}"] = w, b
        return save_arrays(path, arrays, dict(self.meta, format=FORMAT, layers=len(self.weights)), sorted(arrays))

    @staticmethod
    def load(path: str | Path) -> NumpyActor:
        def names(meta: dict) -> list[str]:
            return sorted(f"{p}{i}" for i in range(int(meta["layers"])) for p in "wb")

        arrays, meta = load_arrays(path, FORMAT, names, "actor")
        n = int(meta["layers"])
        return NumpyActor([arrays[f"w{i}"] for i in range(n)], [arrays[f"b{i}"] for i in range(n)], meta)
