"""The one split of maps into training, validation and test sets, disjoint by name, generator seed and content.

- **train**: what a learned method trains on and what baselines are tuned on
  (``scripts/tune_baselines.py``).
- **validation**: every choice about a method (checkpoint, hyperparameters, training seed, the
  constant-action ablation's angles); never trained on.
- **test**: reported by ``fleet eval --generalization``; never trained on, never used for a choice.

The sets:

- generated layouts (``world.generate.generate_indoor``): training seeds ``TRAIN_SEEDS`` (``fleet train
  --map generated`` takes seeds ``--seed`` on, inside it), validation and test seeds from ranges of
  their own. Each seed fixes its map's size, 100-400 cells a side (:func:`generated_size`).
- Explore-Bench (read from ``../shared/maps/explore-bench``, never copied into the repository): ``room``
  trained and picked the shipped actors. Ranked by the fraction of cells equal to ``room``'s
  (room_with_corner 0.94, corner 0.81, corridor 0.80, loop 0.68, loop_with_corridor 0.50), the most
  alike train, ``corridor`` validates, and the two least alike test. All six share one building
  outline, so they are a near test; ``warehouse`` and the generated test seeds are the far one.
- bundled (``scripts/make_maps.py``: generator outputs): ``office`` *is* generated map 7 at 250 x 250
  and ``office_cluttered`` 95% of generated map 3's cells, both inside every ``--map generated``
  training run so far, so they train. ``warehouse`` (400 x 600, other generator options) tests;
  ``campus`` (1000 x 1000) is left out: too slow for many episodes.
- a test map counts as seen if its grid equals, or agrees on at least ``SAME`` of its cells with, a
  training or validation map (:func:`check_unseen`, which ``--maps DIR`` also passes through).

numpy only (no torch): robot processes and the world may import it.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from world.grid import Cell
from world.maps import GroundTruth, MapError, bundled_maps, load_map, random_starts

SETS = ("train", "validation", "test")
TRAIN_SEEDS = range(0, 1_000_000)
VALIDATION_SEEDS = range(1_000_000, 1_001_000)
TEST_SEEDS = range(2_000_000, 2_001_000)
SEEDS = {"train": TRAIN_SEEDS, "validation": VALIDATION_SEEDS, "test": TEST_SEEDS}
SIDES = (100, 400)
#: How many generated maps the validation and test sets hold (the first seeds of their ranges).
GENERATED = {"validation": 4, "test": 6}
EXPLORE_BENCH_DIR = Path(__file__).resolve().parents[2] / "shared" / "maps" / "explore-bench"
EXPLORE_BENCH = {"train": ("room", "room_with_corner", "corner"), "validation": ("corridor",),
                 "test": ("loop", "loop_with_corridor")}
BUNDLED = {"train": ("office", "office_cluttered"), "validation": (), "test": ("warehouse",)}
#: Two grids of one shape with at least this fraction of cells equal are one layout (unrelated
#: generated 250 x 250 maps agree on 0.76-0.79 of their cells).
SAME = 0.9
_SIZE_SALT = 0x5175  # keeps a seed's size draw apart from the generator's own use of the seed


@dataclass(frozen=True)
class MapRef:
    """One map of the split: where it comes from and how to build it."""

    name: str
    source: str  # "generated", "explore-bench" or "bundled"
    seed: int | None = None

    def load(self, bench_dir: Path = EXPLORE_BENCH_DIR) -> GroundTruth:
        """The ground truth; Explore-Bench maps are read from ``bench_dir``."""
        if self.source == "generated":
            return generated(int(self.seed))  # type: ignore[arg-type]
        if self.source == "bundled":
            return load_map(bundled_maps()[self.name])
        path = Path(bench_dir) / f"{self.name}.yaml"
        if not path.exists():
            raise MapError(f"Explore-Bench map {self.name!r} not found at {path} (see --bench-dir)")
        return load_map(path)


def generated_size(seed: int) -> tuple[int, int]:
    """(height, width) of generated map ``seed``, each drawn from [100, 400] by the seed."""
    h, w = np.random.default_rng([_SIZE_SALT, seed]).integers(SIDES[0], SIDES[1] + 1, size=2)
    return int(h), int(w)


def generated(seed: int, side: int | None = None) -> GroundTruth:
    """Generated map ``seed`` at its own size (or ``side`` x ``side``, for quick runs), named ``gen<seed>_<h>x<w>``."""
    from world.generate import generate_indoor

    h, w = generated_size(seed) if side is None else (side, side)
    return GroundTruth(generate_indoor(h, w, seed), 0.1, f"gen{seed}_{h}x{w}")


_varied = generated  # for load_maps, whose ``generated`` argument (a count) hides the function


def which_set(seed: int) -> str | None:
    """The set a generator seed belongs to (``None``: no set's)."""
    return next((s for s, r in SEEDS.items() if seed in r), None)


def refs(which: str, generated_maps: int | None = None) -> list[MapRef]:
    """The maps of one set; ``generated_maps`` overrides how many generated ones (training has no fixed count)."""
    if which not in SETS:
        raise ValueError(f"unknown set {which!r}; choose from {', '.join(SETS)}")
    n = GENERATED.get(which, 20) if generated_maps is None else generated_maps
    seeds = SEEDS[which][:n]
    return ([MapRef(n, "explore-bench") for n in EXPLORE_BENCH[which]] +
            [MapRef(n, "bundled") for n in BUNDLED[which]] +
            [MapRef(f"gen{s}_{'x'.join(map(str, generated_size(s)))}", "generated", s) for s in seeds])


@dataclass(frozen=True)
class Episode:
    """One map, robot count and start seed: the unit every method is run on."""

    truth: GroundTruth
    robots: int
    seed: int
    starts: tuple[Cell, ...]

    @property
    def key(self) -> tuple[str, int, int]:
        return self.truth.name, self.robots, self.seed


def episodes(maps: list[GroundTruth], robots: tuple[int, ...] = (2, 4), seeds: int = 5) -> list[Episode]:
    """Seed-major list of episodes (a prefix covers every map); starts from ``random_starts`` and the seed."""
    return [Episode(m, n, s, tuple(random_starts(m, n, np.random.default_rng(s))))
            for s in range(seeds) for m in maps for n in robots]


def content_hash(truth: GroundTruth) -> str:
    """SHA-256 of a grid's shape and cells: the same layout under another name has the same hash."""
    h = hashlib.sha256(np.asarray(truth.shape, dtype=np.int64).tobytes())
    h.update(np.ascontiguousarray(truth.cells, dtype=np.uint8).tobytes())
    return h.hexdigest()


def seen_maps(bench_dir: Path = EXPLORE_BENCH_DIR, generated_maps: int = 20) -> dict[str, np.ndarray]:
    """``set:name`` -> grid of the training and validation maps a test map must not be.

    Training generated maps are a range too large to list: the first ``generated_maps`` seeds at
    their split size and at the 250 x 250 of ``load_maps(["generated"])`` stand in for it.
    """
    from world.generate import generate_indoor

    out: dict[str, np.ndarray] = {}
    for which in ("train", "validation"):
        for ref in refs(which, generated_maps if which == "train" else None):
            if ref.source == "explore-bench" and not (Path(bench_dir) / f"{ref.name}.yaml").exists():
                continue
            out[f"{which}:{ref.name}"] = ref.load(bench_dir).cells
    for s in TRAIN_SEEDS[:generated_maps]:
        out[f"train:generated{s}"] = generate_indoor(250, 250, s)
    return out


def match(truth: GroundTruth, seen: dict[str, np.ndarray]) -> str | None:
    """The seen map ``truth`` is (same content hash, or the same shape with at least ``SAME`` of its cells equal)."""
    h = content_hash(truth)
    for name, cells in seen.items():
        if cells.shape == truth.shape and (content_hash(GroundTruth(cells)) == h or
                                           float(np.mean(cells == truth.cells)) >= SAME):
            return name
    return None


def check_unseen(maps: list[GroundTruth], bench_dir: Path = EXPLORE_BENCH_DIR) -> None:
    """Raise :class:`MapError` if any of ``maps`` is (nearly) a training or validation map."""
    seen = seen_maps(bench_dir)
    hits = [f"{m.name} (= {hit})" for m in maps if (hit := match(m, seen)) is not None]
    if hits:
        raise MapError(f"not test maps, they are (nearly) training or validation maps: {', '.join(hits)}")


def load_maps(specs: list[str], generated: int = 20, seed: int = 0) -> list[GroundTruth]:
    """Map specs -> ground truths: files, bundled names, folders of .yaml maps, ``generated`` or
    ``generated-varied``.

    ``generated`` stands for that many seeded 250x250 layouts (seeds ``seed``, ``seed + 1``, ...), which
    must be training seeds (:data:`TRAIN_SEEDS`: the validation and test seeds stay unseen);
    ``generated-varied`` for the same seeds at their own sizes, 100-400 cells a side
    (:func:`generated`, as the test set's generated maps are drawn). It lives here, not in
    ``world.maps``, because the seed rule is the split's.
    """
    from world.generate import generate_indoor

    maps: list[GroundTruth] = []
    for spec in specs:
        if spec in ("generated", "generated-varied"):
            if not (seed in TRAIN_SEEDS and seed + generated - 1 in TRAIN_SEEDS):
                raise MapError(f"generated seeds {seed}-{seed + generated - 1} leave the training range "
                               f"{TRAIN_SEEDS.start}-{TRAIN_SEEDS.stop - 1} (world.splits)")
            maps += [GroundTruth(generate_indoor(250, 250, seed + i), 0.1, f"generated{seed + i}")
                     if spec == "generated" else _varied(seed + i) for i in range(generated)]
        elif Path(spec).is_dir():
            maps += [load_map(p) for p in sorted(Path(spec).glob("*.yaml"))]
        else:
            maps.append(load_map(spec))
    if not maps:
        raise MapError(f"no maps found in {specs}")
    return maps
