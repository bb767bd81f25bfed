"""The frontier-scorer actor as plain arrays, run with numpy alone (robot processes import no torch).

Scores candidate frontiers (:mod:`agents.candidates`) with one weight set for any number of
candidates: a per-candidate MLP embedding, one single-head self-attention layer over the real
candidates (residual), and a per-candidate score head, plus an optional fixed linear prior on the
features (``meta["prior"]``, e.g. the cost function's trade-off: the network learns a correction to
it); padding scores ``MASKED``. The file is an
``.npz`` of float32 arrays (``PARAMS``) and a ``meta`` JSON string with their SHA-256, loaded with
``allow_pickle=False``; :mod:`agents.scorer` holds the torch twin that trains it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agents.actor_numpy import ActorFileError, load_arrays, save_arrays

FORMAT = "fleet-scorer-v1"
MASKED = -1e9  # score (and attention logit) of a padding candidate: finite, so an all-padding set stays finite
#: Parameter names and shapes in (n_features F, hidden H); weights are (in, out): x @ w + b.
PARAMS = ("e1_w", "e1_b", "e2_w", "e2_b", "q_w", "k_w", "v_w", "o_w", "o_b", "s1_w", "s1_b", "s2_w", "s2_b")


def param_shapes(n_features: int, hidden: int) -> dict[str, tuple[int, ...]]:
    """Every parameter's shape for ``n_features`` inputs per candidate and ``hidden`` units."""
    f, h = n_features, hidden
    return {"e1_w": (f, h), "e1_b": (h,), "e2_w": (h, h), "e2_b": (h,), "q_w": (h, h), "k_w": (h, h),
            "v_w": (h, h), "o_w": (h, h), "o_b": (h,), "s1_w": (h, h), "s1_b": (h,), "s2_w": (h, 1), "s2_b": (1,)}


def prior_vector(meta: dict, n_features: int) -> np.ndarray | None:
    """The linear prior's weights (one per feature) from ``meta["prior"]``; ``None`` when there is none."""
    raw = meta.get("prior")
    if raw is None:
        return None
    try:
        w = np.asarray(raw, np.float64)
    except (TypeError, ValueError):
        raise ActorFileError(f"prior: expected {n_features} numbers, got {raw!r}") from None
    if w.shape != (n_features,) or not np.all(np.isfinite(w)):
        raise ActorFileError(f"prior: expected {n_features} finite numbers, got {raw!r}")
    return w


class NumpyScorer:
    """Candidate scores from features (..., K, F) and mask (..., K); :meth:`choose` is the robot's pick."""

    def __init__(self, params: dict[str, np.ndarray], meta: dict | None = None) -> None:
        if set(params) != set(PARAMS):
            raise ActorFileError(f"a scorer needs parameters {PARAMS}, got {sorted(params)}")
        f, h = params["e1_w"].shape
        for name, shape in param_shapes(f, h).items():
            if params[name].shape != shape:
                raise ActorFileError(f"{name}: shape {params[name].shape}, expected {shape}")
        self.p = {k: np.asarray(v, np.float64) for k, v in params.items()}
        self.meta = meta or {}
        self.prior = prior_vector(self.meta, f)

    @property
    def n_features(self) -> int:
        return self.p["e1_w"].shape[0]

    def __call__(self, features: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Scores (..., K); padding rows score ``MASKED``."""
        p = self.p
        x = np.asarray(features, np.float64)
        if x.shape[-1] != self.n_features:
            raise ValueError(f"candidates have {x.shape[-1]} features, the scorer expects {self.n_features}")
        m = np.asarray(mask, bool)
        e = np.maximum(np.maximum(x @ p["e1_w"] + p["e1_b"], 0.0) @ p["e2_w"] + p["e2_b"], 0.0)
        q, k, v = e @ p["q_w"], e @ p["k_w"], e @ p["v_w"]
        logits = np.where(m[..., None, :], q @ np.swapaxes(k, -1, -2) / np.sqrt(q.shape[-1]), MASKED)
        att = np.exp(logits - logits.max(axis=-1, keepdims=True))
        att /= att.sum(axis=-1, keepdims=True)
        h = e + (att @ v) @ p["o_w"] + p["o_b"]
        s = (np.maximum(h @ p["s1_w"] + p["s1_b"], 0.0) @ p["s2_w"] + p["s2_b"])[..., 0]
        if self.prior is not None:
            s = s + x @ self.prior
        return np.where(m, s, MASKED)

    def choose(self, features: np.ndarray, mask: np.ndarray) -> int | None:
        """The highest-scoring real candidate (ties: the lowest index); ``None`` without candidates."""
        if not np.any(mask):
            return None
        return int(np.argmax(self(features, mask)))

    def save(self, path: str | Path) -> Path:
        return save_arrays(path, {k: self.p[k] for k in PARAMS}, dict(self.meta, format=FORMAT), list(PARAMS))

    @staticmethod
    def load(path: str | Path) -> NumpyScorer:
        arrays, meta = load_arrays(path, FORMAT, lambda meta: list(PARAMS), "scorer")
        return NumpyScorer(arrays, meta)


def prior_only(like: NumpyScorer) -> NumpyScorer:
    """The scorer with its network's score head zeroed: the prior alone (no prior: every score 0, the nearest)."""
    return NumpyScorer({k: np.zeros_like(v) if k.startswith("s2") else v for k, v in like.p.items()},
                       dict(like.meta))
