"""Regenerate the maps bundled in ``world/maps/`` from the procedural generator.

Usage: ``python scripts/make_maps.py`` (deterministic: the same seeds give the same files).
"""

from __future__ import annotations

from pathlib import Path

from world.generate import generate_indoor
from world.maps import GroundTruth, save_map

#: name -> (height, width, seed, generator keyword arguments)
BUNDLED = {
    "office": (250, 250, 7, {}),
    "office_cluttered": (250, 250, 3, {"clutter": 0.08}),
    "warehouse": (400, 600, 5, {"max_room": 80, "clutter": 0.05}),
    "campus": (1000, 1000, 2, {}),
}


def main() -> None:
    out = Path(__file__).resolve().parents[1] / "world" / "maps"
    out.mkdir(exist_ok=True)
    for name, (h, w, seed, kwargs) in BUNDLED.items():
        truth = GroundTruth(generate_indoor(h, w, seed, **kwargs), 0.1, name)
        path = save_map(truth, out / f"{name}.yaml", image_format="png")
        print(f"{path.relative_to(out.parent.parent)}: {h}x{w}, seed {seed}")


if __name__ == "__main__":
    main()
