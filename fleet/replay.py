"""``fleet replay DIR``: a run's output folder as an animated GIF of the exploration.

The run's ``metrics.json`` names the map, start cells and sensor range, and
``trajectories.csv`` holds every robot's cells in order. The replay re-runs the
sensor along those trajectories (the same ray caster as the run, so the known map
grows exactly as the run's fused map did, fused every step) and draws each frame
with numpy and Pillow: free white, occupied black, unknown grey, every robot's
trajectory and position in its own colour, the step and coverage on top. Robots
advance one trajectory cell per step, as in a lock-step run.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from fleet.report import ROBOT_COLOURS, read_trajectories
from fleet.rosbag import open_map
from world.grid import FREE, OCCUPIED, UNKNOWN
from world.maps import MapError
from world.sensor import DEFAULT_RANGE, resense

GREY = 158


def _rgb(hex_colour: str) -> tuple[int, int, int]:
    return tuple(int(hex_colour[i : i + 2], 16) for i in (1, 3, 5))


def load_run(run_dir: Path) -> tuple[dict, list[list[tuple[int, int]]]]:
    """The run's metrics and trajectories, with a clear error when the folder is not a run's."""
    try:
        metrics = json.loads((run_dir / "metrics.json").read_text())
        trails = read_trajectories(run_dir / "trajectories.csv")
    except (OSError, ValueError, KeyError) as exc:
        raise MapError(f"{run_dir}: not a run's output folder (metrics.json, trajectories.csv): {exc}") from None
    if "map" not in metrics or not trails:
        raise MapError(f"{run_dir}: metrics.json names no map, or trajectories.csv is empty")
    return metrics, trails


def render(run_dir: Path, out: Path | None = None, *, frames: int = 200, fps: int = 15, width: int = 640,
           progress: Callable[[int, int], None] | None = None) -> Path:
    """Write the replay GIF (default ``DIR/replay.gif``); at most ``frames`` frames, evenly spaced in steps."""
    metrics, trails = load_run(run_dir)
    truth = open_map(metrics["map"])
    known_after = resense(truth.cells, trails, int(metrics.get("sensor_range", DEFAULT_RANGE)))
    explorable_mask = truth.explorable.reshape(-1)
    explorable = max(int(truth.n_explorable), 1)
    scale = max(1, width // truth.shape[1])
    length = max(len(t) for t in trails)
    shown = np.unique(np.linspace(0, length - 1, min(frames, length)).round().astype(int))
    colours = [np.array(_rgb(ROBOT_COLOURS[u % len(ROBOT_COLOURS)]), np.uint8) for u in range(len(trails))]
    arrays = [np.asarray(t, dtype=np.int64) for t in trails]
    images: list[Image.Image] = []
    step = -1
    for i, k in enumerate(shown):
        while step < k:
            known, step = next(known_after), step + 1
        flat_known = known.reshape(-1)
        img = np.full((*truth.shape, 3), GREY, dtype=np.uint8)
        img[known == FREE] = 255
        img[known == OCCUPIED] = 0
        for u, t in enumerate(arrays):
            upto = t[: k + 1]
            img[upto[:, 0], upto[:, 1]] = colours[u]
        frame = Image.fromarray(np.kron(img, np.ones((scale, scale, 1), np.uint8)))
        draw = ImageDraw.Draw(frame)
        for u, t in enumerate(arrays):
            r, c = t[min(k, len(t) - 1)]
            draw.ellipse([c * scale - 3 * scale, r * scale - 3 * scale, c * scale + 3 * scale, r * scale + 3 * scale],
                         fill=tuple(int(x) for x in colours[u]), outline=(0, 0, 0))
        coverage = np.count_nonzero(flat_known[explorable_mask] != UNKNOWN) / explorable
        draw.rectangle([0, 0, frame.width, 14], fill=(255, 255, 255))
        draw.text((4, 2), f"{truth.name}  step {k}  coverage {coverage:.1%}  robots {len(arrays)}", fill=(0, 0, 0))
        images.append(frame)
        if progress is not None:
            progress(i + 1, len(shown))
    out = out or run_dir / "replay.gif"
    images[0].save(out, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return out
