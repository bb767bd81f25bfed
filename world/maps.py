"""Ground-truth maps: loading (ROS map_server YAML+PGM, plain images), saving, validation.

Every loader returns a :class:`GroundTruth` whose ``cells`` use the paper's states:
free 0, occupied 1, and unknown 2 for the outside of the building (never traversable,
never explorable). Problems are reported as :class:`MapError` with a message that
says what is wrong with which file.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import yaml
from PIL import Image, UnidentifiedImageError
from scipy import ndimage

from world.grid import FREE, OCCUPIED, UNKNOWN, Cell, in_bounds

MAX_SIDE = 4000
BUNDLED_DIR = Path(str(resources.files("world") / "maps"))


class MapError(ValueError):
    """A map file or a start cell cannot be used; the message says why."""


@dataclass(frozen=True)
class GroundTruth:
    """A ground-truth occupancy grid and its metadata."""

    cells: np.ndarray
    resolution: float = 0.1
    name: str = "map"
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)  # map_server's: x, y (m), yaw (rad) of the lower-left corner

    @property
    def shape(self) -> tuple[int, int]:
        return self.cells.shape  # type: ignore[return-value]

    @functools.cached_property
    def free(self) -> np.ndarray:
        """Mask of free cells, computed once (read-only: every caller shares it)."""
        mask = self.cells == FREE
        mask.setflags(write=False)
        return mask

    @property
    def explorable(self) -> np.ndarray:
        return self.cells != UNKNOWN

    @property
    def n_explorable(self) -> int:
        return int(np.count_nonzero(self.cells != UNKNOWN))


def bundled_maps() -> dict[str, Path]:
    """Maps shipped with the package, by name."""
    return {p.stem: p for p in sorted(BUNDLED_DIR.glob("*.yaml"))}


def resolve_map_path(spec: str | Path) -> Path:
    """A path, or the name of a bundled map (``office``), to an existing file."""
    path = Path(spec)
    if path.exists():
        return path
    bundled = bundled_maps()
    if str(spec) in bundled:
        return bundled[str(spec)]
    raise MapError(f"map {str(spec)!r}: no such file, and no bundled map of that name "
                   f"(bundled: {', '.join(bundled) or 'none'})")


def load_map(spec: str | Path, *, keep_largest: bool = False) -> GroundTruth:
    """Load a ROS map_server ``.yaml``, or a ``.pgm``/``.png`` image, and validate it.

    With ``keep_largest`` a map whose free space falls apart keeps only its largest
    free component (the rest becomes occupied); otherwise that is a :class:`MapError`.
    """
    path = resolve_map_path(spec)
    if path.suffix.lower() in (".yaml", ".yml"):
        truth = _load_ros_yaml(path)
    else:
        truth = GroundTruth(_image_to_cells(_read_image(path), path), 0.1, path.stem)
    cells = check_connected(truth.cells, keep_largest=keep_largest, source=str(path))
    return GroundTruth(cells, truth.resolution, truth.name, truth.origin)


def _read_image(path: Path) -> np.ndarray:
    try:
        with Image.open(path) as img:
            img.load()
            if img.mode not in ("L", "1", "P", "RGB", "RGBA", "I", "I;16"):
                raise MapError(f"{path}: unsupported image mode {img.mode}")
            gray = np.asarray(img.convert("L"), dtype=np.uint8)
    except FileNotFoundError:
        raise MapError(f"{path}: file not found") from None
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise MapError(f"{path}: not a readable image ({exc})") from None
    if gray.ndim != 2 or min(gray.shape) < 3:
        raise MapError(f"{path}: image of shape {gray.shape} is too small for a map")
    if max(gray.shape) > MAX_SIDE:
        raise MapError(f"{path}: image of shape {gray.shape} exceeds {MAX_SIDE} cells a side")
    return gray


def _image_to_cells(gray: np.ndarray, path: Path, *, negate: bool = False,
                    occupied_thresh: float = 0.65, free_thresh: float = 0.196) -> np.ndarray:
    """map_server's trinary interpretation: p = (255 - v) / 255 is the occupancy probability."""
    p = gray.astype(np.float64) / 255.0 if negate else (255.0 - gray) / 255.0
    cells = np.full(gray.shape, UNKNOWN, dtype=np.uint8)
    cells[p > occupied_thresh] = OCCUPIED
    cells[p < free_thresh] = FREE
    if not np.any(cells == FREE):
        raise MapError(f"{path}: the map has no free cell")
    return cells


def _load_ros_yaml(path: Path) -> GroundTruth:
    try:
        meta = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise MapError(f"{path}: file not found") from None
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise MapError(f"{path}: not valid YAML ({exc})") from None
    if not isinstance(meta, dict):
        raise MapError(f"{path}: expected a map_server mapping with 'image' and 'resolution'")
    missing = [k for k in ("image", "resolution") if k not in meta]
    if missing:
        raise MapError(f"{path}: missing key(s) {', '.join(missing)}")
    try:
        resolution = float(meta["resolution"])
        occ = float(meta.get("occupied_thresh", 0.65))
        free = float(meta.get("free_thresh", 0.196))
        negate = bool(int(meta.get("negate", 0)))
    except (TypeError, ValueError) as exc:
        raise MapError(f"{path}: resolution, occupied_thresh, free_thresh and negate must be numbers ({exc})") from None
    if not resolution > 0:
        raise MapError(f"{path}: resolution must be positive, got {resolution}")
    origin = _origin(meta.get("origin", [0.0, 0.0, 0.0]), path)
    if not 0 <= free < occ <= 1:
        raise MapError(f"{path}: need 0 <= free_thresh < occupied_thresh <= 1, got {free} and {occ}")
    mode = meta.get("mode", "trinary")
    if mode != "trinary":
        raise MapError(f"{path}: only map_server mode 'trinary' is supported, got {mode!r}")
    image = Path(str(meta["image"]))
    image = image if image.is_absolute() else path.parent / image
    if not image.exists():
        raise MapError(f"{path}: image file {image} does not exist")
    cells = _image_to_cells(_read_image(image), image, negate=negate,
                            occupied_thresh=occ, free_thresh=free)
    return GroundTruth(cells, resolution, path.stem, origin)


def _origin(value: object, path: Path) -> tuple[float, float, float]:
    """map_server's ``origin: [x, y, yaw]`` as three finite floats, or a :class:`MapError`."""
    try:
        x, y, yaw = (float(v) for v in value)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise MapError(f"{path}: origin must be a list of three numbers [x, y, yaw], got {value!r}") from None
    if not all(np.isfinite((x, y, yaw))):
        raise MapError(f"{path}: origin must be finite, got {value!r}")
    return x, y, yaw


def free_components(cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Labels of free components and their sizes (largest first).

    4-connected: robots move diagonally only when both orthogonal neighbours are
    free, so two free regions touching at a corner are not connected for them.
    """
    labels, n = ndimage.label(cells == FREE)
    sizes = np.bincount(labels.ravel(), minlength=n + 1)[1:]
    return labels, np.sort(sizes)[::-1]


def check_connected(cells: np.ndarray, *, keep_largest: bool = False, source: str = "map") -> np.ndarray:
    """Return ``cells`` if its free space is one component, else fix it or raise."""
    labels, sizes = free_components(cells)
    if len(sizes) <= 1:
        return cells
    if not keep_largest:
        shown = ", ".join(str(int(s)) for s in sizes[:8]) + (", ..." if len(sizes) > 8 else "")
        raise MapError(f"{source}: free space is not connected: {len(sizes)} components of sizes "
                       f"{shown} cells; pass keep_largest (CLI: --keep-largest) to keep only the largest")
    counts = np.bincount(labels.ravel())
    counts[0] = 0
    out = cells.copy()
    out[(labels != 0) & (labels != int(np.argmax(counts)))] = OCCUPIED
    return out


def check_starts(truth: GroundTruth, starts: list[Cell]) -> None:
    """Raise :class:`MapError` unless every start is a distinct free cell inside the map."""
    seen: dict[Cell, int] = {}
    for i, s in enumerate(starts):
        if tuple(s) in seen:
            raise MapError(f"robot {i} starts on the same cell {tuple(s)} as robot {seen[tuple(s)]}")
        seen[tuple(s)] = i
        if not in_bounds(truth.shape, s):
            raise MapError(f"start of robot {i} at {s} lies outside the {truth.shape[0]}x{truth.shape[1]} map")
        state = int(truth.cells[s])
        if state != FREE:
            what = {OCCUPIED: "occupied", UNKNOWN: "outside the building"}[state]
            raise MapError(f"start of robot {i} at {s} is not free (it is {what})")


def random_starts(truth: GroundTruth, n: int, rng: np.random.Generator) -> list[Cell]:
    """``n`` distinct free cells drawn with ``rng``."""
    free = np.flatnonzero(truth.cells.ravel() == FREE)
    if n > free.size:
        raise MapError(f"cannot place {n} robots on {free.size} free cells")
    picks = rng.choice(free, size=n, replace=False)
    return [(int(p // truth.shape[1]), int(p % truth.shape[1])) for p in picks]


def jittered_starts(truth: GroundTruth, base: list[Cell], seed: int, radius: int = 5) -> list[Cell]:
    """``base`` for seed 0; otherwise a free cell within ``radius`` of each base cell."""
    if seed == 0:
        return list(base)
    rng = np.random.default_rng(seed)
    out: list[Cell] = []
    for r, c in base:
        rr, cc = np.mgrid[max(r - radius, 0): r + radius + 1, max(c - radius, 0): c + radius + 1]
        ok = (rr < truth.shape[0]) & (cc < truth.shape[1])
        rr, cc = rr[ok], cc[ok]
        free = truth.cells[rr, cc] == 0
        cand = [(int(a), int(b)) for a, b in zip(rr[free], cc[free], strict=True) if (int(a), int(b)) not in out]
        out.append(cand[int(rng.integers(len(cand)))])
    return out


def save_map(truth: GroundTruth, yaml_path: str | Path, image_format: str = "pgm") -> Path:
    """Write ``truth`` as a ROS map_server pair (``name.yaml`` + ``name.pgm`` or ``.png``)."""
    if image_format not in ("pgm", "png"):
        raise ValueError(f"image_format must be 'pgm' or 'png', got {image_format!r}")
    yaml_path = Path(yaml_path)
    pgm = yaml_path.with_suffix("." + image_format)
    gray = np.full(truth.shape, 205, dtype=np.uint8)
    gray[truth.cells == FREE] = 254
    gray[truth.cells == OCCUPIED] = 0
    Image.fromarray(gray, mode="L").save(pgm)
    h = truth.shape[0] * truth.resolution
    w = truth.shape[1] * truth.resolution
    meta = {"image": pgm.name, "resolution": truth.resolution, "origin": [-w / 2, -h / 2, 0.0],
            "negate": 0, "occupied_thresh": 0.65, "free_thresh": 0.196}
    yaml_path.write_text(yaml.safe_dump(meta, sort_keys=False))
    return yaml_path
