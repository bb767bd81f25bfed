"""Baseline parameters tuned on the training maps (``scripts/tune_baselines.py --write``), read as defaults.

``tuned.json`` maps a policy name to ``{"params": {...}, ...}`` (plus how they were found, and
``"adopted": false`` where the tuned values lost to the defaults on the validation maps: then they
are not the defaults, ``NAME@tuned`` still runs them). A policy with no adopted entry keeps its
constructor's defaults; ``make_policy(name, untuned=True)`` always does.
"""

from __future__ import annotations

import json
from pathlib import Path

TUNED_FILE = Path(__file__).with_name("tuned.json")


def load(path: Path | None = None) -> dict:
    """The whole tuned file (``{}`` when it does not exist)."""
    path = TUNED_FILE if path is None else Path(path)
    return json.loads(path.read_text()) if path.exists() else {}


def tuned_params(name: str, path: Path | None = None, adopted_only: bool = False) -> dict:
    """Tuned constructor arguments of policy ``name`` (``{}``: none tuned, or with ``adopted_only`` none
    adopted: an entry with ``"adopted": false`` lost to the defaults on the validation maps)."""
    entry = load(path).get(name, {})
    if adopted_only and not entry.get("adopted", True):
        return {}
    return dict(entry.get("params", {}))


def adopted(name: str, path: Path | None = None) -> bool:
    """Whether policy ``name`` has tuned values that are its defaults."""
    return bool(tuned_params(name, path, adopted_only=True))


def write(entries: dict[str, dict], path: Path | None = None) -> Path:
    """Merge ``{name: {"params": ..., ...}}`` into the tuned file; other policies' entries stay."""
    path = TUNED_FILE if path is None else Path(path)
    data = load(path) | entries
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    return path
